# spider-hil with the software plant:   docker compose -f docker/compose.yaml up
# The lab (real drone over Bluetooth PAN, host networking):
#   docker compose -f docker/compose.yaml --profile lab up bridge-lab
name: spider-hil

services:
  plant:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: spider-hil:latest
    # Software plant in real time (200 Hz wall clock), truth profile.
    command: ["plant", "--bind", "0.0.0.0:14560", "--profile", "truth"]
    # Real-time 200 Hz stepping asks for SCHED_FIFO (falls back, and says which scheduling
    # it got, without it). The image runs as a non-root user, for whom cap_add does not
    # apply: RLIMIT_RTPRIO is what allows SCHED_FIFO. On a cgroup-v1 host the container
    # also needs a real-time budget: add docker/compose.rt-cgroupv1.yaml (lab guide).
    cap_add: ["SYS_NICE"]
    ulimits:
      rtprio: 99
    healthcheck:
      disable: true
    restart: unless-stopped

  bridge:
    image: spider-hil:latest
    depends_on:
      - plant
    command: ["serve", "--config", "/etc/spider-hil/bridge.toml"]
    # `docker compose stop/down` sends SIGTERM: the service lands a flying vehicle first and
    # exits at the latest after the FAILSAFE backstop (a landing from the geofence ceiling
    # + 1 s: 11.7 s with bridge.toml). The grace period must be longer, or docker's SIGKILL
    # leaves the vehicle to the relay's 50 ms cut in the air (docs/lab-guide.md, "Stopping").
    stop_grace_period: 30s
    cap_add: ["SYS_NICE"]
    ulimits:
      rtprio: 99
    ports:
      # Zenoh endpoint for clients on this host only: tcp/127.0.0.1:7447. bridge.toml has
      # no users (every client is an operator), so do not publish it on other interfaces
      # without configuring [zenoh] users (docs/zenoh-api.md, "Roles").
      - "127.0.0.1:7447:7447"
    volumes:
      - ./config:/etc/spider-hil:ro          # service configuration (bridge.toml)
      - flights:/var/log/spider-hil          # flight recorder files (named volume)
    restart: unless-stopped

  bridge-lab:
    profiles: ["lab"]
    image: spider-hil:latest
    # The real drone: backend spider+udp://192.168.1.1:14560 over Bluetooth PAN (bnep0),
    # which only the host's network namespace sees.
    network_mode: host
    command: ["serve", "--config", "/etc/spider-hil/bridge-lab.toml"]
    # SIGTERM lands first (backstop 7.9 s with bridge-lab.toml): see `bridge` above.
    stop_grace_period: 30s
    cap_add: ["SYS_NICE"]
    ulimits:
      rtprio: 99
    volumes:
      - ./config:/etc/spider-hil:ro
      - flights:/var/log/spider-hil

# A named volume starts with the image's ownership of /var/log/spider-hil (the non-root
# user), so the recorder can write; copy flights out with
#   docker compose -f docker/compose.yaml cp bridge:/var/log/spider-hil ./flights
volumes:
  flights:
