# The image every fcswarm service of a docker-compose run uses (see 'fcswarm compose').
FROM python:3.11-slim
WORKDIR /src
COPY pyproject.toml README.md ./
COPY fcswarm fcswarm
COPY agent agent
COPY planner planner
COPY simworld simworld
COPY hwbridge hwbridge
RUN pip install --no-cache-dir .
WORKDIR /run
ENTRYPOINT []
