# The dempc-market service in a container: the REST API under /v1 and the 5-minute market
# clock (`dempc serve`), listening on port 8000. Start-up applies the database migrations
# (app.runtime.open_market) and creates the first operator from DEMPC_OPERATOR_CLIENT_ID /
# DEMPC_OPERATOR_CLIENT_SECRET.
#
# Build, from the repository root:
#   docker build -f docker/Dockerfile -t dempc-market .
# Run on SQLite in a named volume (the data dir /var/lib/dempc):
#   docker run --rm -p 8000:8000 -v dempc-data:/var/lib/dempc \
#     -e DEMPC_OPERATOR_CLIENT_ID=operator -e DEMPC_OPERATOR_CLIENT_SECRET='a-long-random-secret' \
#     dempc-market
# With PostgreSQL (docker/compose.yaml; export the two DEMPC_OPERATOR_* variables first):
#   docker compose -f docker/compose.yaml up
# Any other dempc command: docker run --rm dempc-market solve lebanon13 --json
#
# tests/test_container.py reads this file: the final stage's USER, EXPOSE, HEALTHCHECK and
# ENTRYPOINT + CMD (JSON exec form), and the build stage's COPY lines (it builds the wheel
# from exactly those files and runs the command from a fresh virtualenv).

# ---------------------------------------------------------------- build: the project's wheel
FROM python:3.11-slim AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY app ./app
COPY solver ./solver
COPY migrations ./migrations
RUN pip wheel --no-deps --wheel-dir /wheels .

# ---------------------------------------------------------------- runtime
FROM python:3.11-slim AS runtime
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
# The wheel and its dependencies (from the package registry) in a virtualenv of their own.
COPY --from=build /wheels /tmp/wheels
RUN python -m venv /opt/dempc \
    && /opt/dempc/bin/pip install /tmp/wheels/*.whl \
    && rm -rf /tmp/wheels
# A fixed non-root user; its home is the data dir, where the SQLite database lives.
RUN groupadd --system --gid 10001 dempc \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/dempc \
       --no-create-home --shell /usr/sbin/nologin dempc \
    && mkdir -p /var/lib/dempc \
    && chown 10001:10001 /var/lib/dempc
ENV PATH=/opt/dempc/bin:$PATH \
    HOME=/var/lib/dempc \
    DATABASE_URL=sqlite:////var/lib/dempc/dempc.db
WORKDIR /var/lib/dempc
USER 10001:10001
EXPOSE 8000
# /healthz: 200 while the database answers and the solver is loaded, else 503 (urlopen raises).
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
ENTRYPOINT ["dempc"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
