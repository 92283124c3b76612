# flexhil images, built offline by deploy/build-image.sh (read it first; in short):
#   deploy/build-image.sh            # -> flexhil:latest (ground) and flexhil-onboard:latest
#
# The build context is the directory build-image.sh prepares (build/image/): wheelhouse/ (the
# locked dependencies), dist/ (the flexhil wheel) and the lock files.  Nothing is downloaded while
# building (docker build --network none): pip installs with --no-index from the wheelhouse,
# checking every dependency against the hashes of deploy/requirements-*.lock.
#
# BASE is python:3.11-slim when a registry has it, else a Debian bookworm root made with
# mmdebstrap (Python 3.11, python3-venv) and docker import; both have python3 on PATH.
#
# Targets, one Dockerfile:
#   ground   every service, the mission driver and the router (docker-compose.yml)
#   onboard  the base dependencies only (no simulation, plotting or mapping reference): what
#            the vehicle's computer runs (`flexhil onboard`, `flexhil mocap`, ...)
ARG BASE=flexhil-base:bookworm

# ------------------------------------------------------------------ common runtime layer
FROM ${BASE} AS runtime
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/flexhil/bin:$PATH \
    FLEXHIL_RUNS_DIR=/app/runs
# The services run as this user (uid 1000, the usual first user of a host, so files written to
# a bind-mounted runs/ belong to them); docker-compose.yml may run the mission as another uid.
RUN groupadd --gid 1000 flexhil \
 && useradd --uid 1000 --gid 1000 --home-dir /home/flexhil --create-home --shell /bin/sh flexhil \
 && mkdir -p /app/runs \
 && chown flexhil:flexhil /app/runs \
 && chmod 1777 /app/runs
WORKDIR /app

# ------------------------------------------------------------------ onboard: base deps only
FROM runtime AS venv-onboard
COPY requirements-onboard.lock /tmp/requirements.lock
COPY wheelhouse /wheels
# The dependencies, each checked against the lock's hash (a layer kept while the lock holds).
RUN python3 -m venv /opt/flexhil \
 && /opt/flexhil/bin/pip install -q --no-index --find-links /wheels --require-hashes --no-deps \
      -r /tmp/requirements.lock
COPY dist /dist
RUN /opt/flexhil/bin/pip install -q --no-index --no-deps /dist/flexhil-*.whl \
 && /opt/flexhil/bin/pip check \
 && /opt/flexhil/bin/pip uninstall -q -y pip setuptools

# The vehicle speaks MAVLink 2's common dialect only (services/onboard/mavlink_link.py imports
# pymavlink.dialects.v20.common, never mavutil): the other 38 generated dialects and MAVLink 1's
# are 80 of the image's MB.
RUN cd /opt/flexhil/lib/python3.11/site-packages/pymavlink/dialects \
 && rm -rf v10 \
 && find v20 -maxdepth 2 -type f ! -name '__init__*' ! -name 'common.*' ! -name 'minimal.*' \
      ! -name 'standard.*' -delete \
 && /opt/flexhil/bin/python -c "from pymavlink.dialects.v20 import common; common.MAVLink"

FROM runtime AS onboard
COPY --from=venv-onboard /opt/flexhil /opt/flexhil
USER flexhil
RUN flexhil --help >/dev/null && flexhil config show --profile hil >/dev/null
ENTRYPOINT ["flexhil"]
CMD ["--help"]

# ------------------------------------------------------------------ ground: everything
FROM runtime AS venv-ground
COPY requirements-ground.lock /tmp/requirements.lock
COPY wheelhouse /wheels
# The dependencies, each checked against the lock's hash (a layer kept while the lock holds).
RUN python3 -m venv /opt/flexhil \
 && /opt/flexhil/bin/pip install -q --no-index --find-links /wheels --require-hashes --no-deps \
      -r /tmp/requirements.lock
COPY dist /dist
RUN /opt/flexhil/bin/pip install -q --no-index --no-deps /dist/flexhil-*.whl \
 && /opt/flexhil/bin/pip check \
 && /opt/flexhil/bin/pip uninstall -q -y pip setuptools

FROM runtime AS ground
COPY --from=venv-ground /opt/flexhil /opt/flexhil
# numba kernels compiled once here, into a cache every container user may read and extend.
ENV NUMBA_CACHE_DIR=/var/cache/flexhil/numba
RUN mkdir -p "$NUMBA_CACHE_DIR" \
 && python -c "from services.occupancy.occupancy import warmup; warmup(); \
from services.vehicle.core.control import warm_up; warm_up()" \
 && chmod -R a+rwX /var/cache/flexhil
USER flexhil
RUN flexhil --help >/dev/null && flexhil config show --profile sim >/dev/null
EXPOSE 7447
ENTRYPOINT ["flexhil"]
CMD ["--help"]
