# posetrack scaled out: one PostgreSQL, one NATS (JetStream on, for later use; the live fan-out
# uses core NATS), three replicas of the same image, and HAProxy in front (WebSockets pass
# through; a replica whose /healthz fails is taken out). `docker compose -f deploy/compose.yaml
# up --build`, then the service is on http://localhost:8080. The first replica to start prints
# the admin token (`docker compose -f deploy/compose.yaml logs posetrack-1 | grep pt_`; the
# others wait their turn and find it).
#
# No Docker engine runs on the project's machines: tests/replicas.rs starts this topology as
# processes (three replicas, one PostgreSQL, one NATS) and kills one with SIGKILL.

x-replica: &replica
  build:
    context: ..
  image: posetrack:latest
  environment:
    POSETRACK_DB: postgres://posetrack:posetrack@postgres:5432/posetrack
    POSETRACK_NATS: nats://nats:4222
    POSETRACK_BIND: 0.0.0.0:8080
    POSETRACK_RETENTION_DAYS: "30"
  depends_on:
    postgres:
      condition: service_healthy
    nats:
      condition: service_started
  restart: unless-stopped
  stop_grace_period: 30s

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: posetrack
      POSTGRES_PASSWORD: posetrack
      POSTGRES_DB: posetrack
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "posetrack"]
      interval: 2s
      retries: 30

  nats:
    image: nats:2.10
    command: ["-js", "-sd", "/data"]
    volumes:
      - natsdata:/data

  posetrack-1: *replica
  posetrack-2: *replica
  posetrack-3: *replica

  lb:
    image: haproxy:2.8
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    ports:
      - "8080:8080"
    depends_on:
      - posetrack-1
      - posetrack-2
      - posetrack-3

volumes:
  pgdata:
  natsdata:
