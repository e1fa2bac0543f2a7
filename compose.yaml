# GauScoreMap deployment: a Zenoh router, every service, the REST gateway, one volume for maps.
#   docker compose up -d                      (CPU image)
#   docker compose --profile sim up -d        (also the simulated robot, for a demo without hardware)
#   docker compose up -d --scale localization=3
# Settings come from the environment (GSM_* = shared, GSM_<SERVICE>_* = one service); see docs/configuration.md.

x-service: &service
  image: gauscoremap:cpu
  build: { context: ., dockerfile: docker/Dockerfile }
  restart: unless-stopped
  depends_on: [router]
  volumes: ["maps:/data"]
  environment: &env
    GSM_ZENOH_MODE: client
    GSM_ZENOH_CONNECT: tcp/router:7447
    GSM_DATA_DIR: /data
    GSM_LOG_FORMAT: json
    GSM_ROBOT_ID: robot0
    GSM_MAP_ID: default
  healthcheck: &health
    interval: 15s
    timeout: 10s
    retries: 5
    start_period: 60s

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    volumes: ["./docker/zenohd.json5:/etc/zenoh/zenohd.json5:ro"]
    ports: ["7447:7447"]

  mapping:
    <<: *service
    command: ["node", "mapping"]
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "mapping"] }

  lifting:
    <<: *service
    command: ["node", "lifting"]
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "lifting"] }

  localization:
    <<: *service
    command: ["node", "localization"]
    deploy: { replicas: 2 }
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "localization"] }

  planning:
    <<: *service
    command: ["node", "planning"]
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "planning"] }

  gateway:
    <<: *service
    command: ["node", "gateway"]
    ports: ["8080:8080"]
    environment:
      <<: *env
      GSM_GATEWAY_HOST: 0.0.0.0
      GSM_GATEWAY_PORT: "8080"
      GSM_GATEWAY_API_KEYS: ${GSM_GATEWAY_API_KEYS:?set GSM_GATEWAY_API_KEYS to one or more comma-separated keys}
    healthcheck: { <<: *health, test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/healthz"] }

  sim:
    <<: *service
    profiles: ["sim"]
    command: ["node", "sim"]
    healthcheck: { <<: *health, test: ["CMD", "gsm", "health", "sim"] }

volumes:
  maps: {}
