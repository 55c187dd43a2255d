# Opt-in: publish PostgreSQL and Redis (both password-protected, from .env) so that workers on
# other machines join the factory (docs/factory.md#across-machines). Use with the main file:
#   docker compose -f docker-compose.yml -f docker-compose.remote.yml up -d
# MENTALSIM_PUBLISH_ADDRESS picks the host address (default: all of them), MENTALSIM_PUBLISH_DB_PORT
# and MENTALSIM_PUBLISH_REDIS_PORT the host ports (5432, 6379: other ones are the worker
# machines' MENTALSIM_DB_PORT and MENTALSIM_REDIS_PORT); firewall them to the worker machines.
services:
  postgres:
    ports:
      - "${MENTALSIM_PUBLISH_ADDRESS:-0.0.0.0}:${MENTALSIM_PUBLISH_DB_PORT:-5432}:5432"
  redis:
    ports:
      - "${MENTALSIM_PUBLISH_ADDRESS:-0.0.0.0}:${MENTALSIM_PUBLISH_REDIS_PORT:-6379}:6379"
