# One image for api, worker and migrate. It installs with the Makefile's own steps
# (`make install`), so CI's `make test` exercises the same install path.
FROM python:3.11-slim

# libegl1, libegl-mesa0, libgl1-mesa-dri: headless EGL rendering of the pixel envs (software, no GPU)
RUN apt-get update \
 && apt-get install -y --no-install-recommends make curl libegl1 libegl-mesa0 libgl1-mesa-dri \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /srv/bcserve
COPY pyproject.toml README.md Makefile ./
COPY client client
COPY app app
COPY worker worker
COPY learning learning
COPY migrations migrations
RUN make install PYTHON=python3 EXTRAS=s3

ENV PATH=/srv/bcserve/.venv/bin:$PATH \
    BCSERVE_DATA_DIR=/data \
    PYTHONUNBUFFERED=1
VOLUME /data
EXPOSE 8000
CMD ["bcserve", "api", "--host", "0.0.0.0", "--port", "8000"]
