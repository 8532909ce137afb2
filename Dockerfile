# One image for every hyloc service (compose.yaml picks the command).
FROM python:3.11-slim-bookworm
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/hyloc
# torch first, so nothing pulls another build: pass the index of your CPU wheels as TORCH_INDEX
ARG TORCH_INDEX=""
RUN pip install --no-cache-dir torch==2.13.0 ${TORCH_INDEX:+--index-url "$TORCH_INDEX"}
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
RUN pip install --no-cache-dir .
ENTRYPOINT ["hyloc"]
