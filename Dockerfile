# Two stages: the wheel is built (with the compiled maze loop) where a compiler is,
# and installed, not editable, into a slim image that has none.
FROM python:3.11-slim AS build
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN pip install --no-cache-dir build && python -m build --wheel --outdir /dist .

FROM python:3.11-slim
# nqc: the rcx backend compiles the bridge before flashing it
RUN apt-get update && apt-get install -y --no-install-recommends nqc && rm -rf /var/lib/apt/lists/*
COPY --from=build /dist/*.whl /tmp/
RUN pip install --no-cache-dir /tmp/*.whl && rm /tmp/*.whl
# Not root; /data (the SQLite volume), /outbox (a robot's undelivered reports) and /tokens
# (the robot tokens docker compose's bootstrap step writes) belong to it.
RUN useradd --create-home --uid 10001 evohil && mkdir -p /data /outbox /tokens && chown evohil:evohil /data /outbox /tokens
USER evohil
WORKDIR /home/evohil
ENTRYPOINT ["evohil"]
