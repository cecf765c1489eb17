# warpgrasp service image. CPU by default; for CUDA:
#   docker build --build-arg BASE=nvidia/cuda:12.4.1-cudnn-runtime-ubuntu22.04 .
# Not built on the project's own machines (they run no Docker engine); kept in step with the
# Makefile: same Debian package, same torch pin, the package with its sam and hf extras.
ARG BASE=python:3.11-slim-bookworm
FROM ${BASE}

ARG TORCH_SPEC="torch==2.14.1 torchvision==0.29.1"
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1

# libusb-1.0-0: open3d fails to import without it. curl: the HEALTHCHECK.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 curl \
    $(command -v python3 >/dev/null || echo python3 python3-pip python3-venv) \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY warpgrasp ./warpgrasp
RUN python3 -m venv /opt/venv \
 && /opt/venv/bin/pip install --upgrade pip \
 && /opt/venv/bin/pip install ${TORCH_SPEC} \
 && /opt/venv/bin/pip install '.[sam,hf]'
ENV PATH=/opt/venv/bin:$PATH

RUN useradd --create-home --uid 10001 warpgrasp
USER warpgrasp
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8000/healthz || exit 1
CMD ["warpgrasp", "serve", "--host", "0.0.0.0", "--port", "8000"]
