# Several replicas of the serving image on one host (docs/DOCKER.md).
#
#   docker compose -f docker/compose.yml up -d --build      # replicas on 127.0.0.1:8001, :8002, :8003
#   curl -s localhost:8001/readyz
#
# Exposure: with the host network each replica binds STEREO_RCNN_BIND, by default 127.0.0.1 (only
# this host can reach it). Put the balancer on the same host, or say so: STEREO_RCNN_BIND=0.0.0.0.
#
# Limits (docs/DOCKER.md): no capabilities, no privilege gain, a read-only root, STEREO_RCNN_MEM_LIMIT
# (default 2g) and 256 pids per replica; /tmp (where uploads over 1 MB are spooled) is a tmpfs of
# STEREO_RCNN_TMPFS (default 320m >= (max_queue + max_concurrent) x 32 MiB uploads), counted in the
# memory limit.
#
# Without a registry: docker/build_base.sh, then BASE_IMAGE=stereo-rcnn-base:local docker compose ... --build
#
# Model: by default each replica serves the model baked into the image (/models/default.onnx links
# to it; the named volume below starts as a copy of the image's /models). To serve another model,
# point STEREO_RCNN_MODEL_DIR at a host folder and STEREO_RCNN_MODEL at the file inside it:
#   STEREO_RCNN_MODEL_DIR=$PWD/runs/export STEREO_RCNN_MODEL=/models/mine.onnx docker compose -f docker/compose.yml up -d
# (the folder must be readable by uid 10001, the image's non-root user).
#
# Networking: network_mode host (no NAT, no docker bridge), so each replica needs its own port:
# STEREO_RCNN_PORT below. Put a load balancer (nginx, HAProxy, a Kubernetes Service, ...) in front of
# the ports; each replica answers 503 with Retry-After when its queue is full, so a balancer can retry
# elsewhere. With the default bridge network you could instead use one service with
# `deploy: {replicas: 3}` and `ports: ["8001-8003:8000"]`.
#
# CPU: each replica runs STEREO_RCNN_THREADS onnxruntime threads; replicas x threads should not exceed
# the host's cores. One replica per core is usually fastest for throughput.

x-detector: &detector
  image: ${STEREO_RCNN_IMAGE:-stereo-rcnn:latest}
  build:
    context: ..
    dockerfile: docker/Dockerfile
    network: host
    args:
      BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
  network_mode: host
  command: ["stereo-rcnn", "serve", "--host", "${STEREO_RCNN_BIND:-127.0.0.1}"]
  restart: unless-stopped
  read_only: true
  cap_drop: [ALL]
  security_opt:
    - no-new-privileges:true
  mem_limit: ${STEREO_RCNN_MEM_LIMIT:-2g}
  memswap_limit: ${STEREO_RCNN_MEM_LIMIT:-2g}
  pids_limit: 256
  tmpfs:
    - /tmp:size=${STEREO_RCNN_TMPFS:-320m},mode=1777,noexec,nosuid,nodev
  volumes:
    - ${STEREO_RCNN_MODEL_DIR:-models}:/models:ro
  stop_grace_period: 20s

x-settings: &settings
  STEREO_RCNN_MODEL: ${STEREO_RCNN_MODEL:-/models/default.onnx}
  STEREO_RCNN_THREADS: ${STEREO_RCNN_THREADS:-1}
  STEREO_RCNN_MAX_CONCURRENT: ${STEREO_RCNN_MAX_CONCURRENT:-1}
  STEREO_RCNN_MAX_QUEUE: ${STEREO_RCNN_MAX_QUEUE:-8}
  STEREO_RCNN_LOG_LEVEL: ${STEREO_RCNN_LOG_LEVEL:-info}
  STEREO_RCNN_LOG_FORMAT: ${STEREO_RCNN_LOG_FORMAT:-json}

services:
  detector-1:
    <<: *detector
    environment:
      <<: *settings
      STEREO_RCNN_PORT: "8001"
  detector-2:
    <<: *detector
    environment:
      <<: *settings
      STEREO_RCNN_PORT: "8002"
  detector-3:
    <<: *detector
    environment:
      <<: *settings
      STEREO_RCNN_PORT: "8003"

volumes:
  # Named, so that on first use Docker fills it from the image's /models (the default model link).
  models: {}
