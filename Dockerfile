# One image for every service of the factory (see docker-compose.yml).
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
RUN pip install .
RUN useradd --create-home mentalsim
USER mentalsim
ENV MENTALSIM_VAR=/home/mentalsim/var
CMD ["mentalsim", "--help"]
