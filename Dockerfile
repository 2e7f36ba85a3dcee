# One image for every flo service and the router; docker-compose.yml picks the command.
# Build arguments (defaults: the public Python image and package indexes):
#   BASE_IMAGE      an image with Python 3.11 (and, where apt cannot run, Mesa's EGL already installed)
#   APT_PACKAGES    1: install Mesa's EGL with apt (0 where the base image has it)
#   PIP_INDEX_URL   the package index; on a machine without one, a wheelhouse in the build context instead:
#                   PIP_FIND_LINKS=/src/wheels PIP_NO_INDEX=1 (wheels/ made with `pip download` on the host)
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

WORKDIR /app
ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_FIND_LINKS=
ARG PIP_NO_INDEX=
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PIP_INDEX_URL=${PIP_INDEX_URL} PIP_FIND_LINKS=${PIP_FIND_LINKS} PIP_NO_INDEX=${PIP_NO_INDEX}
COPY . /src
RUN if [ -n "$PIP_NO_INDEX" ]; then pip install --no-cache-dir torch==2.13.0; \
    else pip install --no-cache-dir --index-url ${TORCH_INDEX} torch==2.13.0; fi \
    && pip install --no-cache-dir /src && rm -rf /src

ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
VOLUME ["/data", "/runs"]
