# One image for every flo service and the router; docker-compose.yml picks the command.
# Build arguments (defaults: the public Python image and package indexes):
#   BASE_IMAGE      an image with Python 3.11 (and, where apt cannot run, Mesa's EGL already installed)
#   APT_PACKAGES    1: install Mesa's EGL with apt (0 where the base image has it)
#   PIP_INDEX_URL   the package index; on a machine without one, a wheelhouse served over HTTP instead:
#                   PIP_FIND_LINKS=http://127.0.0.1:PORT/ PIP_NO_INDEX=1, built with --network host
#                   (what `make compose-test` does: scripts/compose_test.py)
#   TORCH_INDEX     where torch comes from (the CPU build by default; README: "Choosing a torch build")
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG APT_PACKAGES=1
# Mesa's software EGL for MuJoCo's offscreen rendering (MUJOCO_GL=egl).
RUN if [ "$APT_PACKAGES" = "1" ]; then \
        apt-get update && apt-get install -y --no-install-recommends \
            libegl1 libgl1 libgles2 libegl-mesa0 libgl1-mesa-dri libglib2.0-0 \
        && rm -rf /var/lib/apt/lists/*; \
    fi

ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_FIND_LINKS=
ARG PIP_NO_INDEX=
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# Build arguments reach pip as environment variables of the RUN steps, and stay out of the image.
ENV PIP_DISABLE_PIP_VERSION_CHECK=1

# Dependencies first, in a layer of their own: a change to the code then rebuilds in seconds, not minutes.
COPY pyproject.toml /src/pyproject.toml
RUN if [ -n "$PIP_NO_INDEX" ]; then pip install --no-cache-dir torch==2.13.0; \
    else pip install --no-cache-dir --index-url ${TORCH_INDEX} torch==2.13.0; fi \
    && python -c "import tomllib; print('\n'.join(tomllib.load(open('/src/pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install --no-cache-dir -r /tmp/requirements.txt setuptools

COPY README.md /src/README.md
COPY common /src/common
COPY flo /src/flo
COPY services /src/services
RUN pip install --no-cache-dir --no-deps --no-build-isolation /src && rm -rf /src

WORKDIR /app
ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
VOLUME ["/data", "/runs"]
