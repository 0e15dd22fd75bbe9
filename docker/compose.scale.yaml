# Three gsdt replicas behind HAProxy, sharing their sessions in Redis: a replica that dies takes no session with it.
#
#   docker compose -f docker/compose.scale.yaml up -d      (the image first: docker/build.sh, which tags gsdt:local)
#   curl -s localhost:8000/readyz                          (through the proxy: any replica)
#
# HAProxy (docker/haproxy.cfg) keeps every request of a session on one replica by hashing its id on a consistent
# ring, health-checks /readyz, and moves a dead replica's sessions to the others, which load them from Redis. Clients
# talk to the proxy only; new sessions (POST /v1/sessions) may land on any replica. The README ("Many replicas")
# says what a client sees when a replica dies and what Redis costs per session.
name: gsdt-scale

x-gsdt: &gsdt
  image: gsdt:local
  environment:
    GSDT_HOST: 0.0.0.0
    GSDT_PORT: "8000"
    GSDT_REDIS_URL: redis://redis:6379/0                # every frame's snapshot; unset: in memory, one replica
    GSDT_MAX_SESSIONS: "64"
    GSDT_SESSION_TTL_S: "300"                           # also the snapshots' TTL in Redis
    GSDT_MAX_BATCH: "2"
    # GSDT_TORCH_THREADS: "2"                          # match the CPU limit of each replica
    # GSDT_API_KEYS: ${GSDT_API_KEYS:-}                # the same keys on every replica
    GSDT_LOG_LEVEL: info
  depends_on:
    redis:
      condition: service_healthy
  healthcheck:
    test: ["CMD", "/opt/gsdt/bin/python", "/opt/gsdt/healthcheck.py"]
    interval: 15s
    timeout: 5s
    start_period: 60s
    retries: 3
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

services:
  redis:
    # The session store: snapshots only (each replica holds its sessions in memory and writes them after every
    # frame), so no persistence; a restarted Redis is filled again by the replicas (see the README).
    image: redis:7.0
    command: ["redis-server", "--save", "", "--appendonly", "no", "--maxmemory", "1gb",
              "--maxmemory-policy", "volatile-ttl"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 5
    restart: unless-stopped
    security_opt:
      - no-new-privileges:true

  gsdt1: *gsdt
  gsdt2: *gsdt
  gsdt3: *gsdt

  proxy:
    image: haproxy:2.6                                  # the version tested (Debian bookworm's haproxy 2.6)
    environment:
      GSDT_PROXY_BIND: :8000
      GSDT_REPLICA_1: gsdt1:8000
      GSDT_REPLICA_2: gsdt2:8000
      GSDT_REPLICA_3: gsdt3:8000
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      gsdt1:
        condition: service_started
      gsdt2:
        condition: service_started
      gsdt3:
        condition: service_started
    restart: unless-stopped
    read_only: true
    security_opt:
      - no-new-privileges:true
