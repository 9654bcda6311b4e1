# One image for the API, the workers and the one-shot migration (docker-compose.yml picks the command).
# The project is installed from its wheel, not from the source tree (tests/service/test_packaging.py builds and
# installs it the same way): the image holds no checkout, so what runs is what the wheel ships — the Alembic
# scripts (service/migrations) and the Mish kernel source included.

FROM python:3.11-slim AS wheel
ENV PIP_NO_CACHE_DIR=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY rff_core rff_core
COPY service service
COPY worker worker
RUN pip wheel --no-deps --wheel-dir /wheels .

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# gcc: the Mish kernel is compiled on first use (rff_core/nn/native.py); without it the pure-torch path runs.
RUN apt-get update && apt-get install -y --no-install-recommends gcc libgomp1 && rm -rf /var/lib/apt/lists/*
# torch first and pinned, CPU wheels (a GPU image would use the CUDA index instead).
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY --from=wheel /wheels /wheels
# Non-editable: the wheel's files land in site-packages; the extras bring the dependencies.
RUN pip install "$(ls /wheels/rff-*.whl)[core,service,worker,monitoring]" && rm -rf /wheels
RUN useradd --create-home rff && mkdir -p /data && chown rff /data
USER rff
WORKDIR /home/rff
ENV RFF_DATA_DIR=/data
EXPOSE 8000
CMD ["rff-service", "api", "--host", "0.0.0.0", "--port", "8000"]
