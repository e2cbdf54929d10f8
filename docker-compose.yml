# A cluster on one compose network: a Zenoh router, one coordinator and N workers.
#
#   PROBLEM=obstacle RUNS=30 docker compose up --build --scale worker=8 --attach coordinator --exit-code-from coordinator
#
# --exit-code-from coordinator ends `docker compose up` (and stops the router and the workers) when the experiment
# ends, with the coordinator's exit code: 0 done, 2 bad input, 3 finished with failed episodes, 130 interrupted.
# --attach coordinator: only its exit counts (and only its log is shown); without it a crashed worker would end the
# whole cluster (--exit-code-from implies --abort-on-container-exit) before its restart policy brings it back.
# Experiment options: PROBLEM (viapoint), RUNS (30), EPISODES (the problem's budget), CMA (reference),
# EXTRA (further approxik-coordinator options, e.g. EXTRA="--space joint --set penalty_vel=0").
# Results land in ${OUT:-./out}/<problem>/ (episodes.parquet, summary.json, best.npz, recording.rrd, the checkpoint
# journal), owned by the owner of this file (or APPROXIK_USER=UID:GID); re-running the same command resumes an
# interrupted experiment.
# The router's port 7447 is published on this host's loopback only. For workers on other machines publish it on
# an address they reach (PUBLISH=0.0.0.0 for every interface; anyone who reaches it can join: see "Securing a
# cluster" in the README), then on the other machines:
#   ROUTER=tcp/<this host>:7447 docker compose up --no-deps --scale worker=16 worker
# or with a router of their own meshed with this one (one router per machine, for many machines):
#   PEER=tcp/<this host>:7447 docker compose up --scale worker=16 router worker
# Workers for all experiments of a study (one coordinator per namespace, started elsewhere):
#   NAMESPACE=rot-0.1,rot-1,rot-10 ROUTER=tcp/<router host>:7447 docker compose up --no-deps --scale worker=16 worker
# (ROUTER: the router the coordinator and the workers connect to; PEER: another router this one connects to;
# NAMESPACE: the coordinator's namespace, one or more comma-separated for workers; PUBLISH, PORT: the host address
# and port the router is published on, default 127.0.0.1 and 7447; OUT: the results folder, default ./out; TAG: the
# image tag, default latest)
name: approxik

services:
  router:
    image: approxik:${TAG:-latest}
    build: .
    init: true
    user: "65534:65534"   # nobody: a router writes nothing
    command: approxik-router --listen tcp/0.0.0.0:7447 ${PEER:+--peer $PEER}
    ports:
      - "${PUBLISH:-127.0.0.1}:${PORT:-7447}:7447"   # only needed for workers outside this compose network
    healthcheck:          # ready: its port accepts connections
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
      interval: 2s
      timeout: 3s
      retries: 30
    restart: on-failure

  coordinator:
    image: approxik:${TAG:-latest}
    build: .
    init: true            # forwards SIGTERM to Python: clean shutdown with a checkpoint
    environment:
      APPROXIK_CONNECT: ${ROUTER:-tcp/router:7447}
      APPROXIK_NAMESPACE: ${NAMESPACE:-default}
      APPROXIK_USER: ${APPROXIK_USER:-}
    depends_on:
      router:
        condition: service_healthy
    # started as root only to create /out for its owner; the experiment runs as that user (docker/run-as-owner)
    command: >-
      run-as-owner /out
      approxik-coordinator --problem ${PROBLEM:-viapoint} --runs ${RUNS:-30} ${EPISODES:+--episodes $EPISODES}
      --cma ${CMA:-reference} --out /out/${PROBLEM:-viapoint} --resume-if-present --no-progress ${EXTRA:-}
    volumes:
      - ${OUT:-./out}:/out
      - ./docker-compose.yml:/project/docker-compose.yml:ro   # its owner owns the results
    restart: "no"         # its exit is the experiment's end (bad input must not loop); re-run to resume

  worker:
    image: approxik:${TAG:-latest}
    build: .
    init: true
    user: "65534:65534"   # nobody: a worker writes nothing
    environment:
      APPROXIK_CONNECT: ${ROUTER:-tcp/router:7447}
      APPROXIK_NAMESPACE: ${NAMESPACE:-default}
    depends_on:
      - router
    command: ["approxik-worker"]
    restart: on-failure   # a crashed worker comes back; a stopped one stays stopped
