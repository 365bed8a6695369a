# The market service on PostgreSQL. From the repository root:
#   export DEMPC_OPERATOR_CLIENT_ID=operator DEMPC_OPERATOR_CLIENT_SECRET='a-long-random-secret'
#   export POSTGRES_PASSWORD='another-random-secret'
#   docker compose -f docker/compose.yaml up --build
# The API is then at http://localhost:8000 (docs at /docs). The secrets come from the
# environment only (compose refuses to start without them): the operator's credentials and
# POSTGRES_PASSWORD (URL-safe characters: it goes into DATABASE_URL). The database is
# reachable only on the compose network (its port is not published).
name: dempc-market

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: dempc
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (the database's password)}
      POSTGRES_DB: dempc
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U dempc -d dempc"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 10s
    restart: unless-stopped

  dempc:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: dempc-market
    environment:
      DATABASE_URL: postgresql+psycopg://dempc:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/dempc
      DEMPC_OPERATOR_CLIENT_ID: ${DEMPC_OPERATOR_CLIENT_ID:?set DEMPC_OPERATOR_CLIENT_ID (the first operator's client_id)}
      DEMPC_OPERATOR_CLIENT_SECRET: ${DEMPC_OPERATOR_CLIENT_SECRET:?set DEMPC_OPERATOR_CLIENT_SECRET (at least 16 characters)}
      DEMPC_FEEDER: ${DEMPC_FEEDER:-lebanon13}
      DEMPC_TIMEZONE: ${DEMPC_TIMEZONE:-America/New_York}
    depends_on:
      postgres:
        condition: service_healthy
    ports:
      - "8000:8000"
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  pgdata:
