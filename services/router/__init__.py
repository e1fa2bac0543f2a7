"""The project's own Zenoh router (``gsm router``), for deployments where the official image cannot be had."""
