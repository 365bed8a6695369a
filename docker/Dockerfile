# The dempc command line in a container (the service arrives with the [4/5] issue).
#   docker build -f docker/Dockerfile -t dempc . && docker run --rm dempc solve lebanon13
FROM python:3.11-slim
WORKDIR /srv/dempc
COPY pyproject.toml README.md ./
COPY solver ./solver
COPY app ./app
RUN pip install --no-cache-dir .
ENTRYPOINT ["dempc"]
CMD ["--help"]
