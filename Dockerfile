FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY evohil evohil
COPY server server
COPY robot_clients robot_clients
COPY sim_fallback sim_fallback
COPY migrations migrations
RUN pip install --no-cache-dir -e .
ENTRYPOINT ["evohil"]
