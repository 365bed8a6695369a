# The dempc command line in a container (the service arrives with the [4/5] issue).
#   docker build -f docker/Dockerfile -t dempc .
#   docker run --rm -v "$PWD/out:/out" dempc simulate --start 11:00 --steps 24 --out /out
FROM python:3.11-slim
WORKDIR /srv/dempc
COPY pyproject.toml README.md ./
COPY solver ./solver
COPY app ./app
RUN pip install --no-cache-dir .
ENTRYPOINT ["dempc"]
CMD ["--help"]
