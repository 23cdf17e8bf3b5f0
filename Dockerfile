# One image for every valvebench service: router, plant, CPU2, CPU1, viewer, CLI.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /opt/valvebench
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
COPY valvebench ./valvebench
RUN pip install . \
    && python -c "import services.plant_bench.core as p, services.cpu2_fast.core as c2, services.cpu1_event.core as c1; p.warm_up(); c2.warm_up(); c1.warm_up()"

# containers do not share /dev/shm: the bench turns Zenoh shared memory off by default
EXPOSE 7447 9090 9876
ENTRYPOINT ["valvebench"]
CMD ["--help"]
