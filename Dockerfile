# One image for the API, the workers and the one-shot migration (docker-compose.yml picks the command).
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN apt-get update && apt-get install -y --no-install-recommends gcc libgomp1 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
# torch first and pinned, CPU wheels (a GPU image would use the CUDA index instead).
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md alembic.ini ./
COPY rff_core rff_core
COPY service service
COPY worker worker
COPY migrations migrations
RUN pip install ".[core,service,worker,monitoring]"
RUN useradd --create-home rff && mkdir -p /data && chown rff /data
USER rff
ENV RFF_DATA_DIR=/data
EXPOSE 8000
CMD ["rff-service", "api", "--host", "0.0.0.0", "--port", "8000"]
