# GauScoreMap deployment: a Zenoh router, every service, the REST gateway, one volume for maps.
#   docker compose up -d                      (CPU image)
#   docker compose --profile sim up -d        (also the simulated robot, for a demo without hardware)
#   docker compose --profile ros up -d        (also the ROS 2 adapter: a ROS 2 robot, docs/ros2.md)
#   docker compose up -d --scale localization=3
#   ... -f compose.yaml -f docker/compose.host.yaml          (every service on the host network, loopback)
#   ... -f compose.yaml -f docker/compose.gsm-router.yaml    (`gsm router` from our image, not eclipse/zenoh)
# Settings come from the environment (GSM_* = shared, GSM_<SERVICE>_* = one service); see docs/configuration.md.
# The bus is secured (TLS with mutual TLS, passwords, access control; docs/security.md): first
#   gsm security init --out bus-credentials --uid 10001 --robots robot0 && export GSM_BUS_CREDENTIALS=./bus-credentials
# Each container mounts only its own folder of it, read-only; nothing of it is committed.

# Volumes: maps (maps, the trained scorer, the gateway's key) and numba-cache (numba's compiled kernels
# outlive a container: a restarted service loads them instead of compiling).
x-service: &service
  image: gauscoremap:cpu
  build: { context: ., dockerfile: docker/Dockerfile }
  restart: unless-stopped
  depends_on: [router]
  environment: &env
    GSM_ZENOH_MODE: client
    GSM_ZENOH_CONNECT: tls/router:7447
    GSM_ZENOH_CONFIG_FILE: /run/gsm/bus/bus.json5
    GSM_DATA_DIR: /data
    GSM_LOG_FORMAT: json
    GSM_ROBOT_ID: robot0
    GSM_MAP_ID: default
  healthcheck: &health
    interval: 15s
    timeout: 30s  # a check is a Python process: seconds on a busy 2-core machine
    retries: 5
    start_period: 60s

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    working_dir: /etc/zenoh  # the config names its certificates relative to its folder
    environment:  # for `gsm router` in its place (docker/compose.gsm-router.yaml): its health check's client
      GSM_ZENOH_CONFIG_FILE: /etc/zenoh/bus.json5
      GSM_ZENOH_CONNECT: tls/127.0.0.1:7447
    volumes: ["${GSM_BUS_CREDENTIALS:?run gsm security init (docs/security.md)}/router:/etc/zenoh:ro"]
    ports: ["7447:7447"]

  mapping:
    <<: *service
    volumes: ["maps:/data", "numba-cache:/var/cache/gsm/numba", "${GSM_BUS_CREDENTIALS:?run gsm security init (docs/security.md)}/mapping:/run/gsm/bus:ro"]
    command: ["node", "mapping"]
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "mapping", "--timeout", "20"] }

  lifting:
    <<: *service
    volumes: ["maps:/data", "numba-cache:/var/cache/gsm/numba", "${GSM_BUS_CREDENTIALS:?run gsm security init (docs/security.md)}/lifting:/run/gsm/bus:ro"]
    command: ["node", "lifting"]
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "lifting", "--timeout", "20"] }

  localization:
    <<: *service
    volumes: ["maps:/data", "numba-cache:/var/cache/gsm/numba", "${GSM_BUS_CREDENTIALS:?run gsm security init (docs/security.md)}/localization:/run/gsm/bus:ro"]
    command: ["node", "localization"]
    deploy: { replicas: 2 }
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "localization", "--timeout", "20"] }

  planning:
    <<: *service
    volumes: ["maps:/data", "numba-cache:/var/cache/gsm/numba", "${GSM_BUS_CREDENTIALS:?run gsm security init (docs/security.md)}/planning:/run/gsm/bus:ro"]
    command: ["node", "planning"]
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "planning", "--timeout", "20"] }

  gateway:
    <<: *service
    volumes: ["maps:/data", "numba-cache:/var/cache/gsm/numba", "${GSM_BUS_CREDENTIALS:?run gsm security init (docs/security.md)}/gateway:/run/gsm/bus:ro"]
    command: ["node", "gateway"]
    ports: ["8080:8080"]
    environment:
      <<: *env
      GSM_GATEWAY_HOST: 0.0.0.0
      GSM_GATEWAY_PORT: "8080"
      GSM_GATEWAY_API_KEYS: ${GSM_GATEWAY_API_KEYS:?set GSM_GATEWAY_API_KEYS to one or more comma-separated keys}
    # the image has no curl: its Python asks /healthz on the port the gateway listens on
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-c", "import os, urllib.request as u; u.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('GSM_GATEWAY_PORT', '8080'), timeout=5)"]

  sim:
    <<: *service
    volumes: ["maps:/data", "numba-cache:/var/cache/gsm/numba", "${GSM_BUS_CREDENTIALS:?run gsm security init (docs/security.md)}/sim:/run/gsm/bus:ro"]
    profiles: ["sim"]
    command: ["node", "sim"]
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "sim", "--timeout", "20"] }

  ros:
    <<: *service
    volumes: ["maps:/data", "numba-cache:/var/cache/gsm/numba", "${GSM_BUS_CREDENTIALS:?run gsm security init (docs/security.md)}/ros:/run/gsm/bus:ro"]
    profiles: ["ros"]
    command: ["node", "ros"]
    environment:
      <<: *env
      GSM_ROS_ENABLED: "true"
      GSM_ROS_LAYOUT: ${GSM_ROS_LAYOUT:-both}
      GSM_ROS_DOMAIN_ID: ${ROS_DOMAIN_ID:-0}
      GSM_ROS_NAMESPACE: ${GSM_ROS_NAMESPACE:-/}
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "ros", "--timeout", "20"] }

volumes:
  maps: {}
  numba-cache: {}
