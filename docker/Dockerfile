# GauScoreMap, CPU image. One image for every service: the command picks it (`node <service>`).
#   docker build -f docker/Dockerfile -t gauscoremap:cpu .
# Air-gapped (no image registry, no package index): a local Debian base and a wheelhouse of every
# dependency, both made by scripts/docker_offline.sh (see docs/deployment.md):
#   docker build --network host -f docker/Dockerfile -t gauscoremap:cpu \
#     --build-arg BASE_IMAGE=gsm-base:bookworm --build-arg WHEELHOUSE=.cache/docker/wheelhouse .
# Works with BuildKit and with the classic builder alike (no RUN --mount, no named contexts).

# Any Debian bookworm with Python 3.11 or with apt to install it: python:3.11-slim, or a debootstrap one.
ARG BASE_IMAGE=python:3.11-slim-bookworm

# ------------------------------------------------------------------------------------------ python
FROM ${BASE_IMAGE} AS python
ENV DEBIAN_FRONTEND=noninteractive LANG=C.UTF-8
# Debian's own base has no Python yet (python:3.11-slim has it under /usr/local).
RUN set -eux; if ! command -v python3 >/dev/null; then \
      apt-get update; apt-get install -y --no-install-recommends python3 python3-venv; \
      apt-get clean; rm -rf /var/lib/apt/lists/* /var/cache/debconf/*-old /var/log/apt /var/log/dpkg.log; \
    fi

# ---------------------------------------------------------------------------------------- deps
FROM python AS deps
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# A folder of wheels in the build context; without any wheel in it, pip uses the package index.
ARG WHEELHOUSE=docker/wheelhouse
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
COPY ${WHEELHOUSE} /wheels
# The CPU torch first (the project's range then installs nothing more: no CUDA build is pulled).
RUN set -eux; python3 -m venv /opt/venv; \
    if ls /wheels/*.whl >/dev/null 2>&1; then \
      echo "--no-index --find-links /wheels" > /opt/pip-args; \
      /opt/venv/bin/pip install --no-index --find-links /wheels "torch==${TORCH_VERSION}"; \
    else \
      # scikit-fmm may come as source only: a compiler in this stage, never in the final image
      : > /opt/pip-args; \
      apt-get update; apt-get install -y --no-install-recommends gcc g++; rm -rf /var/lib/apt/lists/*; \
      /opt/venv/bin/pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"; \
    fi

# The dependencies in their own layer, which only a change of pyproject.toml rebuilds: the project's
# metadata without its code (and a placeholder readme).
WORKDIR /src
COPY pyproject.toml ./
RUN touch README.md && /opt/venv/bin/pip install $(cat /opt/pip-args) ".[hf]" && /opt/venv/bin/pip uninstall -y gauscoremap
# What no service runs (~340 MB): torch's C++ headers, test binaries and test data, the test suites.
RUN cd /opt/venv/lib/python3.11/site-packages \
    && rm -rf torch/include torch/test torch/bin/test_* torch/bin/*Test torch/bin/protoc* \
    && find . -depth -type d -name tests -prune -exec rm -rf {} +

# --------------------------------------------------------------------------------------- build
# The project apart from the venv, so that a change of code copies a few MB into the final image
# instead of the whole venv again.
FROM deps AS build
COPY README.md ./
COPY shared ./shared
COPY services ./services
RUN /opt/venv/bin/pip install $(cat /opt/pip-args) --no-deps --target /opt/project . \
    && mv /opt/project/bin /opt/project-bin

# ---------------------------------------------------------------------------------------- final
FROM python
# The system libraries the wheels load: libusb (open3d at import), libEGL / libGL / libX11 (open3d links
# them, though no service opens a display or a GL context), libgomp (open3d's and numba's threads).
RUN set -eux; apt-get update; \
    apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libegl1 libgl1 libx11-6; \
    apt-get clean; rm -rf /var/lib/apt/lists/* /var/cache/debconf/*-old /var/log/apt /var/log/dpkg.log; \
    useradd --system --uid 10001 --user-group --create-home --home-dir /home/gsm gsm
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 OMP_WAIT_POLICY=PASSIVE \
    NUMBA_CACHE_DIR=/var/cache/gsm/numba GSM_DATA_DIR=/data
COPY --from=deps /opt/venv /opt/venv
COPY --from=build /opt/project /opt/venv/lib/python3.11/site-packages/
COPY --from=build /opt/project-bin /opt/venv/bin/
# /data is the maps volume; a new named volume takes this folder's owner, so the user can write it.
RUN mkdir -p /data /var/cache/gsm/numba && chown gsm:gsm /data /var/cache/gsm/numba
LABEL org.opencontainers.image.title=gauscoremap
USER gsm
WORKDIR /home/gsm
VOLUME ["/data"]
EXPOSE 8080 7447
ENTRYPOINT ["gsm"]
CMD ["node", "gateway"]
