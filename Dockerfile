# One image for every flo service; docker-compose.yml picks the command.
FROM python:3.11-slim

# Mesa's software EGL for MuJoCo's offscreen rendering (MUJOCO_GL=egl).
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libgl1 libgles2 libegl-mesa0 libgl1-mesa-dri libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# CPU torch from the PyTorch index; for a GPU build choose another index (README: "Choosing a torch build").
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --no-cache-dir --index-url ${TORCH_INDEX} torch==2.13.0
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
COPY flo ./flo
RUN pip install --no-cache-dir .

ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
VOLUME ["/data", "/runs"]
