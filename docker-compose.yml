# evohil in containers.
#
#   EVOHIL_OPERATOR_TOKEN=evo_... docker compose up
#
# The default: PostgreSQL, two server processes on it (ports 8000 and 8001 on
# 127.0.0.1; put any load balancer in front), a bootstrap step that registers
# the simulated robots with the operator token and keeps their tokens on a
# volume, and two simulated maze robots, one on each server.  Nothing to paste
# by hand.
#
# Profiles:
#   --profile sqlite   one server on a SQLite volume instead (the embedded
#                      default; run it alone: docker compose --profile sqlite up server-sqlite)
#   --profile asguard  a simulated AsGuard rover (board emulator on MuJoCo + its daemon over slcan)
#   --profile biped    a simulated five-link biped for FSM runs (optimizer steady-state)
#
# CI cannot run Docker here; it validates this file with `docker-compose config`.

x-evohil: &evohil
  build: .
  environment: &server-env
    EVOHIL_OPERATOR_TOKEN: ${EVOHIL_OPERATOR_TOKEN:?set EVOHIL_OPERATOR_TOKEN}
    EVOHIL_DATABASE_URL: postgresql+psycopg://evohil:evohil@postgres:5432/evohil

x-healthcheck: &server-health
  test: ["CMD", "python", "-c", "import httpx; httpx.get('http://127.0.0.1:8000/healthz').raise_for_status()"]
  interval: 5s
  retries: 20

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: evohil
      POSTGRES_PASSWORD: evohil
      POSTGRES_DB: evohil
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "evohil", "-d", "evohil"]
      interval: 2s
      retries: 30

  # Migrates once (the servers also migrate at start, under an advisory lock; this keeps their start quick).
  migrate:
    <<: *evohil
    command: ["db", "upgrade"]
    depends_on:
      postgres:
        condition: service_healthy

  server-1:
    <<: *evohil
    command: ["server", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *server-env
      # Stable across restarts and container re-creation: a restart extends only this server's leases.
      EVOHIL_SERVER_NAME: server-1
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck: *server-health
    depends_on:
      migrate:
        condition: service_completed_successfully

  server-2:
    <<: *evohil
    command: ["server", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *server-env
      # Stable across restarts and container re-creation: a restart extends only this server's leases.
      EVOHIL_SERVER_NAME: server-2
    ports:
      - "127.0.0.1:8001:8000"
    healthcheck: *server-health
    depends_on:
      migrate:
        condition: service_completed_successfully

  # Registers each simulated robot once; its token goes to the tokens volume (idempotent: a token there is kept).
  bootstrap:
    <<: *evohil
    entrypoint: ["sh", "-c"]
    command:
      - >-
        evohil robot register sim-1 --kind rcx-wallfollower --class simulated --server http://server-1:8000 --token-file /tokens/sim-1 &&
        evohil robot register sim-2 --kind rcx-wallfollower --class simulated --server http://server-1:8000 --token-file /tokens/sim-2 &&
        evohil robot register biped-1 --kind biped-walk --class simulated --server http://server-1:8000 --token-file /tokens/biped-1 &&
        evohil robot register rover-1 --kind asguard-gait --server http://server-1:8000 --token-file /tokens/rover-1
    volumes:
      - robot-tokens:/tokens
    depends_on:
      server-1:
        condition: service_healthy

  sim-robot-1:
    build: .
    command: ["robot", "run", "--server", "http://server-1:8000", "--token-file", "/tokens/sim-1", "--backend", "sim-maze", "--no-progress", "--outbox", "/outbox"]
    volumes:
      - robot-tokens:/tokens:ro
      - sim1-outbox:/outbox
    depends_on:
      bootstrap:
        condition: service_completed_successfully

  sim-robot-2:
    build: .
    command: ["robot", "run", "--server", "http://server-2:8000", "--token-file", "/tokens/sim-2", "--backend", "sim-maze", "--no-progress", "--outbox", "/outbox"]
    volumes:
      - robot-tokens:/tokens:ro
      - sim2-outbox:/outbox
    depends_on:
      bootstrap:
        condition: service_completed_successfully
      server-2:
        condition: service_healthy

  server-sqlite:
    build: .
    profiles: ["sqlite"]
    command: ["server", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      EVOHIL_OPERATOR_TOKEN: ${EVOHIL_OPERATOR_TOKEN:?set EVOHIL_OPERATOR_TOKEN}
      EVOHIL_DATABASE_URL: sqlite:////data/evohil.db
    volumes:
      - sqlite-data:/data
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck: *server-health

  sim-rover:
    build: .
    profiles: ["asguard"]
    # The board emulator and the daemon share the container: the emulator's
    # SLCAN socket is on 127.0.0.1, as a USB adapter is local to its lab PC.
    entrypoint: ["sh", "-c"]
    command:
      - >-
        evohil sim asguard --tcp 0 > /tmp/board &
        until [ -s /tmp/board ]; do sleep 0.2; done;
        exec evohil robot run --server http://server-1:8000 --token-file /tokens/rover-1 --backend asguard-can
        --can-interface slcan --can-channel "$$(head -n 1 /tmp/board)" --no-progress --outbox /outbox
    volumes:
      - robot-tokens:/tokens:ro
      - rover-outbox:/outbox
    depends_on:
      bootstrap:
        condition: service_completed_successfully

  sim-biped:
    build: .
    profiles: ["biped"]
    # Each robot of a fleet is its own service: copy this one (and its bootstrap line) to add more.
    command: ["robot", "run", "--server", "http://server-2:8000", "--token-file", "/tokens/biped-1", "--backend", "sim-biped", "--no-progress", "--outbox", "/outbox"]
    volumes:
      - robot-tokens:/tokens:ro
      - biped-outbox:/outbox
    depends_on:
      bootstrap:
        condition: service_completed_successfully
      server-2:
        condition: service_healthy

volumes:
  postgres-data:
  sqlite-data:
  robot-tokens:
  biped-outbox:
  rover-outbox:
  sim1-outbox:
  sim2-outbox:
