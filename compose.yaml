# hyloc on one host with containers: zenohd is the router, every service connects to it.
#   docker compose up zenohd recorder          # then: docker compose run --rm replayer
#   docker compose --profile localisation up   # + bev, gp serve (System 1) and mcl --init gp (System 2)
# The localisation profile needs ./data/ndt_map.npz (hyloc map build) and ./data/gp.pt (hyloc gp train).
# Data and recordings are bind-mounted from ./data and ./recordings.
x-hyloc: &hyloc
  image: hyloc:latest
  build: .
  environment:
    HYLOC_CONNECT: tcp/zenohd:7447
    HYLOC_LISTEN: tcp/0.0.0.0:0
  depends_on: [zenohd]
  volumes:
    - ./data:/data
    - ./recordings:/recordings
  init: true            # forwards SIGTERM so services close their sessions and finish MCAP files
  stop_grace_period: 5s

services:
  zenohd:
    image: eclipse/zenoh:1.0.0
    command: ["-l", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports: ["127.0.0.1:7447:7447"]

  recorder:
    <<: *hyloc
    command: ["record", "-o", "/recordings/hyloc.mcap"]

  replayer:
    <<: *hyloc
    command: ["replay", "nclt", "--data", "/data/nclt", "--session", "2012-02-12", "--no-progress"]

  status:
    <<: *hyloc
    command: ["status", "--watch"]
    profiles: [tools]

  mcl:
    <<: *hyloc
    command: ["mcl", "--map", "/data/ndt_map.npz", "--init", "gp"]
    profiles: [localisation]

  bev:
    <<: *hyloc
    command: ["bev"]
    profiles: [localisation]

  gp:
    <<: *hyloc
    command: ["gp", "serve", "--model", "/data/gp.pt", "--map", "/data/ndt_map.npz"]
    profiles: [localisation]
