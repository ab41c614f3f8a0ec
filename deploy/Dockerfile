# The image every fcswarm service of a docker-compose run uses (see 'fcswarm compose'); the build
# context is the repository root. Built from the wheel, as a user would install it: the build stage
# makes the wheel, the final stage installs only that wheel (no sources, no editable install), so the
# image runs exactly what tests/packaging/test_install.py checks.
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY fcswarm fcswarm
COPY agent agent
COPY planner planner
COPY simworld simworld
COPY hwbridge hwbridge
RUN pip wheel --no-cache-dir --no-deps -w /wheels .

FROM python:3.11-slim
COPY --from=build /wheels /wheels
# with the hw extra (cflib, pure Python): the bridges of a 'compose --bodies cfemu' run fly through it
RUN pip install --no-cache-dir "$(ls /wheels/fcswarm-*.whl)[hw]" && rm -rf /wheels
WORKDIR /run
ENTRYPOINT []
