# Every service on the host's network, all traffic on loopback (machines where containers may not use
# a bridge network, and robots whose other software speaks on the host's network):
#   docker compose -f compose.yaml -f docker/compose.host.yaml [--profile sim] up -d
# GSM_ROUTER_PORT (7447) and GSM_GATEWAY_PORT (8080) pick the loopback ports; the bus stays secured
# (make the credentials with `gsm security init ... --listen tls/127.0.0.1:PORT`, docs/security.md). Published `ports:` of
# compose.yaml mean nothing here: compose v2 ignores them; compose 1.29 rejects them beside host
# networking, so render the two files with `docker-compose config` and drop them (scripts/test_deploy.py).
# Host networking gives every container the host's hostname and each its own PID 1; the host's PID
# namespace keeps the instance names `<hostname>-<pid>` of the replicas distinct (as under `gsm up`).

x-host: &host
  network_mode: host
  pid: host
  environment: &env
    GSM_ZENOH_CONNECT: tls/127.0.0.1:${GSM_ROUTER_PORT:-7447}

services:
  router:
    network_mode: host
    pid: host
    # zenohd: the endpoint on its command line; `gsm router` (docker/compose.gsm-router.yaml): from the environment
    command: ["-c", "/etc/zenoh/zenohd.json5", "--listen", "tls/127.0.0.1:${GSM_ROUTER_PORT:-7447}"]
    environment:
      <<: *env
      GSM_ZENOH_LISTEN: tls/127.0.0.1:${GSM_ROUTER_PORT:-7447}
  mapping: *host
  lifting: *host
  localization: *host
  planning: *host
  sim: *host
  ros: *host
  gateway:
    <<: *host
    environment:
      <<: *env
      GSM_GATEWAY_HOST: 127.0.0.1
      GSM_GATEWAY_PORT: ${GSM_GATEWAY_PORT:-8080}
