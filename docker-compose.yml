# Server on a SQLite volume plus two simulated robots.
#   EVOHIL_OPERATOR_TOKEN=evo_... docker compose up
# Register the robots once (evohil robot register sim-1 ...) and put their
# tokens in SIM1_TOKEN / SIM2_TOKEN.  PostgreSQL arrives with the multi-server issue.
# An AsGuard-like rover too (board emulator on MuJoCo + its daemon over slcan):
#   register a robot of kind asguard-gait, then ROVER_TOKEN=evr_... docker compose --profile asguard up
# A simulated five-link biped (MuJoCo) for FSM evolution (optimizer steady-state):
#   register a robot of kind biped-walk (or biped-balance), then BIPED_TOKEN=evr_... docker compose --profile biped up
services:
  server:
    build: .
    command: ["server", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      EVOHIL_OPERATOR_TOKEN: ${EVOHIL_OPERATOR_TOKEN:?set EVOHIL_OPERATOR_TOKEN}
      EVOHIL_DATABASE_URL: sqlite:////data/evohil.db
    volumes:
      - evohil-data:/data
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import httpx; httpx.get('http://127.0.0.1:8000/healthz').raise_for_status()"]
      interval: 5s
      retries: 10

  sim-robot-1:
    build: .
    command: ["robot", "run", "--server", "http://server:8000", "--backend", "sim-maze", "--no-progress", "--outbox", "/outbox"]
    environment:
      EVOHIL_ROBOT_TOKEN: ${SIM1_TOKEN:?register sim-1 and set SIM1_TOKEN}
    volumes:
      - sim1-outbox:/outbox
    depends_on:
      server:
        condition: service_healthy

  sim-robot-2:
    build: .
    command: ["robot", "run", "--server", "http://server:8000", "--backend", "sim-maze", "--no-progress", "--outbox", "/outbox"]
    environment:
      EVOHIL_ROBOT_TOKEN: ${SIM2_TOKEN:?register sim-2 and set SIM2_TOKEN}
    volumes:
      - sim2-outbox:/outbox
    depends_on:
      server:
        condition: service_healthy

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
        exec evohil robot run --server http://server:8000 --backend asguard-can
        --can-interface slcan --can-channel "$$(head -n 1 /tmp/board)" --no-progress --outbox /outbox
    environment:
      EVOHIL_ROBOT_TOKEN: ${ROVER_TOKEN:?register an asguard-gait robot and set ROVER_TOKEN}
    volumes:
      - rover-outbox:/outbox
    depends_on:
      server:
        condition: service_healthy

  sim-biped:
    build: .
    profiles: ["biped"]
    # Each robot of a fleet is its own service: copy this one with its own token to add more.
    command: ["robot", "run", "--server", "http://server:8000", "--backend", "sim-biped", "--no-progress", "--outbox", "/outbox"]
    environment:
      EVOHIL_ROBOT_TOKEN: ${BIPED_TOKEN:?register a biped-walk robot and set BIPED_TOKEN}
    volumes:
      - biped-outbox:/outbox
    depends_on:
      server:
        condition: service_healthy

volumes:
  evohil-data:
  biped-outbox:
  rover-outbox:
  sim1-outbox:
  sim2-outbox:
