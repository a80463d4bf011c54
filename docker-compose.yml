# The service in one container (embedded default). The scaled topology (PostgreSQL, Chroma server, Redis queue
# and event bus, separate `sevln worker` processes) comes in a later issue.
#   SEVLN_API_KEYS='robot-secret:robot,viewer-secret:viewer,admin-secret:admin' docker compose up --build
services:
  sevln:
    build:
      context: .
      args:
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
    image: sevln:latest
    ports:
      - "127.0.0.1:${SEVLN_PORT:-8000}:8000"
    environment:
      SEVLN_API_KEYS: ${SEVLN_API_KEYS:?set SEVLN_API_KEYS to key:role pairs (robot, viewer, admin)}
      SEVLN_LLM_BASE_URL: ${SEVLN_LLM_BASE_URL:-}
      SEVLN_LLM_MODEL: ${SEVLN_LLM_MODEL:-}
      SEVLN_LLM_API_KEY: ${SEVLN_LLM_API_KEY:-}
      SEVLN_DATA_DIR: /shared-data
    volumes:
      - sevln-data:/data
      - ${SEVLN_DATA_DIR:-./var/no-data}:/shared-data:ro
    restart: unless-stopped

volumes:
  sevln-data:
