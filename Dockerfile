FROM python:3.11-slim
# nqc: the rcx backend compiles the bridge before flashing it
# gcc, libc6-dev: setup.py compiles the maze simulator's stepping loop (optional, about 15x faster)
RUN apt-get update && apt-get install -y --no-install-recommends nqc gcc libc6-dev && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml setup.py README.md alembic.ini ./
COPY evohil evohil
COPY server server
COPY robot_clients robot_clients
COPY sim_fallback sim_fallback
COPY migrations migrations
COPY firmware firmware
RUN pip install --no-cache-dir -e .
ENTRYPOINT ["evohil"]
