# A cluster on one compose network: a Zenoh router, one coordinator and N workers.
#
#   PROBLEM=obstacle RUNS=30 UID=$(id -u) GID=$(id -g) \
#     docker compose up --build --scale worker=8 --exit-code-from coordinator
#
# --exit-code-from coordinator ends `docker compose up` (and stops the router and the workers) when the experiment
# ends, with the coordinator's exit code: 0 done, 2 bad input, 3 finished with failed episodes, 130 interrupted.
# Experiment options: PROBLEM (viapoint), RUNS (30), EPISODES (the problem's budget), CMA (reference),
# EXTRA (further approxik-coordinator options, e.g. EXTRA="--space joint --set penalty_vel=0").
# Results land in ./out/<problem>/ (episodes.parquet, summary.json, best.npz, recording.rrd, the checkpoint
# journal), owned by UID:GID; re-running the same command resumes an interrupted experiment.
# Workers on other machines join with:  approxik-worker --connect tcp/<this host>:7447
# or, with this file on the other machine:  ROUTER=tcp/<this host>:7447 docker compose up --no-deps --scale worker=16 worker
# or with a router of their own meshed with this one (one router per machine, for many machines):
#   PEER=tcp/<this host>:7447 docker compose up --scale worker=16 router worker
# Workers for all experiments of a study (one coordinator per namespace, started elsewhere):
#   NAMESPACE=rot-0.1,rot-1,rot-10 ROUTER=tcp/<router host>:7447 docker compose up --no-deps --scale worker=16 worker
# (ROUTER: the router the coordinator and the workers connect to; PEER: another router this one connects to;
# NAMESPACE: the coordinator's namespace, one or more comma-separated for workers; TAG: the image tag, default latest)
# The router may equally be the official image: eclipse/zenoh:<eclipse-zenoh version> with
# command ["-l", "tcp/0.0.0.0:7447", "--no-multicast-scouting"].
name: approxik

services:
  router:
    image: approxik:${TAG:-latest}
    build: .
    init: true
    command: approxik-router --listen tcp/0.0.0.0:7447 ${PEER:+--peer $PEER}
    ports:
      - "7447:7447"     # only needed for workers outside this compose network
    restart: on-failure

  coordinator:
    image: approxik:${TAG:-latest}
    build: .
    init: true            # forwards SIGTERM to Python: clean shutdown with a checkpoint
    user: "${UID:-1000}:${GID:-1000}"
    environment:
      APPROXIK_CONNECT: ${ROUTER:-tcp/router:7447}
      APPROXIK_NAMESPACE: ${NAMESPACE:-default}
    depends_on:
      - router
    command: >-
      approxik-coordinator --problem ${PROBLEM:-viapoint} --runs ${RUNS:-30} ${EPISODES:+--episodes $EPISODES}
      --cma ${CMA:-reference} --out /out/${PROBLEM:-viapoint} --resume-if-present --no-progress ${EXTRA:-}
    volumes:
      - ./out:/out
    restart: "no"         # its exit is the experiment's end (bad input must not loop); re-run to resume

  worker:
    image: approxik:${TAG:-latest}
    build: .
    init: true
    environment:
      APPROXIK_CONNECT: ${ROUTER:-tcp/router:7447}
      APPROXIK_NAMESPACE: ${NAMESPACE:-default}
    depends_on:
      - router
    command: ["approxik-worker"]
    restart: on-failure   # a crashed worker comes back; a stopped one stays stopped
