# The project's own router (`gsm router`, from the GauScoreMap image) instead of the official
# eclipse/zenoh image, for hosts that cannot pull it; the same config (the secured router's zenohd.json5
# of `gsm security init`, mounted at /etc/zenoh) and compose.yaml's client settings for its health check:
#   docker compose -f compose.yaml [-f docker/compose.host.yaml] -f docker/compose.gsm-router.yaml up -d
# (this file last: it replaces the router's command).
services:
  router:
    image: gauscoremap:cpu
    command: ["router", "--config", "/etc/zenoh/zenohd.json5"]
    # the image's VOLUME /data (the maps) is nothing to the router: a tmpfs there keeps docker from making
    # an anonymous volume that each `down` without -v would leave behind
    tmpfs: ["/data"]
    healthcheck:
      test: ["CMD", "gsm", "health", "router", "--timeout", "20"]
      interval: 15s
      timeout: 30s
      retries: 5
      start_period: 30s
