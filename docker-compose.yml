# A cluster on one compose network: a Zenoh router, one coordinator and N workers.
#
#   PROBLEM=viapoint RUNS=30 docker compose up --build --scale worker=8
#
# Workers on other machines join with:  approxik-worker --connect tcp/<this host>:7447
# Results land in ./out/<problem>/ (episodes.parquet, summary.json, the checkpoint journal);
# re-running the same command resumes an interrupted experiment.
# The router may equally be the official image: eclipse/zenoh:<eclipse-zenoh version> with
# command ["-l", "tcp/0.0.0.0:7447", "--no-multicast-scouting"].
name: approxik

x-approxik: &approxik
  build: .
  image: approxik:0.1.0
  init: true            # forwards SIGTERM to Python: clean shutdown with a checkpoint
  environment:
    APPROXIK_CONNECT: tcp/router:7447
    APPROXIK_NAMESPACE: ${NAMESPACE:-default}
  depends_on:
    - router

services:
  router:
    image: approxik:0.1.0
    build: .
    init: true
    command: ["approxik-router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"     # only needed for workers outside this compose network

  coordinator:
    <<: *approxik
    command:
      - approxik-coordinator
      - --problem
      - ${PROBLEM:-viapoint}
      - --runs
      - "${RUNS:-30}"
      - --out
      - /out/${PROBLEM:-viapoint}
      - --resume-if-present
      - --no-progress
    volumes:
      - ./out:/out
    restart: on-failure

  worker:
    <<: *approxik
    command: ["approxik-worker"]
    restart: unless-stopped
