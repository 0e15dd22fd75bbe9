# The gsdt tracking service, ready to sit behind another application.
#
#   docker compose -f docker/compose.yaml up -d --build        (or: podman-compose -f docker/compose.yaml up -d)
#
# Apps on the same compose network reach it at http://gsdt:8000 (REST: POST /v1/sessions, then
# POST /v1/sessions/{id}/frames with an image/jpeg body; WebSocket: ws://gsdt:8000/v1/sessions/{id}/stream).
# The host port mapping is only for trying it from the host; behind an app, drop "ports" and keep it internal.
# This one replica holds its sessions in memory; for several that share them in Redis behind HAProxy (a replica
# that dies takes no session with it) use docker/compose.scale.yaml (README: "Many replicas").
name: gsdt

services:
  gsdt:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      # args:
      #   BASE: python:3.11-slim
      #   REQUIRE_MODEL: "1"
    image: gsdt:local
    # Every setting is a GSDT_* variable (see the README); these are the defaults spelled out, change what you need.
    environment:
      GSDT_HOST: 0.0.0.0
      GSDT_PORT: "8000"
      GSDT_DEVICE: cpu
      GSDT_PRECISION: auto                              # bf16 with fp32 heads where the CPU runs bf16 fast
      # GSDT_WEIGHTS: /models/my_checkpoint.pt        # unset: the bundled model (mount a volume for your own)
      # GSDT_INPUT_SIZE: 768x576                       # unset: the checkpoint's
      GSDT_MAX_SESSIONS: "64"
      GSDT_SESSION_TTL_S: "300"
      GSDT_MAX_BATCH: "2"                               # 2 on a CPU, 8 on a GPU
      GSDT_MAX_BATCH_WAIT_MS: "5"
      GSDT_MAX_IMAGE_BYTES: "16777216"
      GSDT_WS_QUEUE_SIZE: "4"
      GSDT_DRAIN_TIMEOUT_S: "3"                         # on SIGTERM; keep it under stop_grace_period below
      # GSDT_TORCH_THREADS: "4"                        # match the CPU limit below
      # GSDT_API_KEYS: ${GSDT_API_KEYS:-}              # comma-separated; set: every route but the probes needs a key
      GSDT_LOG_LEVEL: info
    ports:
      - "127.0.0.1:8000:8000"
    # volumes:
    #   - ./models:/models:ro
    healthcheck:
      # The image's own HEALTHCHECK, spelled out: GET /healthz with the image's Python (no curl inside).
      test: ["CMD", "/opt/gsdt/bin/python", "/opt/gsdt/healthcheck.py"]
      interval: 15s
      timeout: 5s
      start_period: 60s
      retries: 3
    # SIGTERM: the service drains its WebSocket streams (at most GSDT_DRAIN_TIMEOUT_S, service/draining.py), uvicorn answers the
    # requests in flight (graceful timeout 10 s) and it exits 0, before compose's kill.
    stop_signal: SIGTERM
    stop_grace_period: 15s
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true
    cap_drop:
      - ALL
    # deploy:
    #   resources:
    #     limits:
    #       cpus: "4"
    #       memory: 4g

  # An example of an application that calls the service: it waits until gsdt is healthy, then streams to it.
  # my-app:
  #   image: my-app:latest
  #   environment:
  #     GSDT_URL: http://gsdt:8000
  #     # GSDT_API_KEY: ${GSDT_API_KEY:-}
  #   depends_on:
  #     gsdt:
  #       condition: service_healthy
  #   # e.g. with the project's client:  gsdt stream /data/video.mp4 --url http://gsdt:8000 --ws -o /data/out.txt
  #   # or plain HTTP:  curl -X POST http://gsdt:8000/v1/sessions  ->  {"session_id": "..."}
  #   #                 curl --data-binary @frame.jpg -H 'Content-Type: image/jpeg' \
  #   #                      http://gsdt:8000/v1/sessions/<id>/frames
