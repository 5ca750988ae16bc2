# spider-hil: one image for the software plant and the flight bridge service.
#   docker compose -f docker/compose.yaml up        (from the repository root)
# Build context is the repository root (compose sets it); nothing is fetched at run time.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1

WORKDIR /opt/spider-hil

# Dependencies first, exactly as locked: pinned versions with their hashes (`make lock`
# regenerates docker/requirements.lock from pyproject.toml's ranges). pip refuses any file
# whose hash is not in the lock, and --no-deps means nothing unlocked comes along.
COPY docker/requirements.lock /tmp/requirements.lock
RUN pip install --require-hashes --no-deps -r /tmp/requirements.lock && rm /tmp/requirements.lock

# Package sources and the shipped gain tables (the service loads them from here).
COPY pyproject.toml setup.py README.md ./
COPY spider_hil ./spider_hil
COPY spider_link ./spider_link
COPY sim_backend ./sim_backend
COPY bridge ./bridge
COPY gains ./gains
# Only the service configs: never a key or a users file (.dockerignore also keeps them
# out of the build context); those are mounted at run time with the config folder.
COPY docker/config/bridge.toml docker/config/bridge-lab.toml /etc/spider-hil/

# Install step (tests/test_docker.py runs the same `pip install .` in a fresh venv): the
# package alone, built with the locked setuptools (no build isolation: nothing fetched).
RUN pip install --no-deps --no-build-isolation . \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin spider \
    && mkdir -p /var/log/spider-hil \
    && chown spider /var/log/spider-hil

USER spider

# Zenoh endpoint of the service (plant speaks MAVLink on UDP 14560 inside the compose net).
EXPOSE 7447/tcp 14560/udp

# Healthy = the service answers its Zenoh `status` query (the plant container overrides it).
HEALTHCHECK --interval=10s --timeout=5s --start-period=10s --retries=3 \
    CMD ["spider-hil", "cmd", "--vehicle", "spider1", "--connect", "tcp/127.0.0.1:7447", "--timeout", "3", "status"]

ENTRYPOINT ["spider-hil"]
CMD ["serve", "--config", "/etc/spider-hil/bridge.toml"]
