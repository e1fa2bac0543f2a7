# GauScoreMap, CPU image. One image for every service: the command picks it (`node <service>`).
#   docker build -f docker/Dockerfile -t gauscoremap:cpu .
FROM python:3.11-slim-bookworm

ARG TORCH_VERSION=2.13.0
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 \
    OMP_WAIT_POLICY=PASSIVE NUMBA_CACHE_DIR=/var/cache/gsm/numba \
    GSM_DATA_DIR=/data

# open3d needs libusb at import; libgomp for its and numba's threads; gcc for scikit-fmm's build.
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 gcc g++ curl \
    && rm -rf /var/lib/apt/lists/*

# The CPU torch first, from its own index, so that nothing pulls a CUDA build.
RUN pip install "torch==${TORCH_VERSION}" --index-url https://download.pytorch.org/whl/cpu

WORKDIR /opt/gauscoremap
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY api_schemas ./api_schemas
RUN pip install ".[hf]" && mkdir -p /data /var/cache/gsm/numba

VOLUME ["/data"]
EXPOSE 8080
ENTRYPOINT ["gsm"]
CMD ["node", "gateway"]
