# One image for every keyservo service: `docker run keyservo keyservo run <service> --connect tcp/router:7447`.
# Stage 1 builds the wheel; the committed weights ride in it as package data (keyservo_models). Stage 2 installs
# only that wheel, so the image holds no checkout and finds its models as every installed copy does.
# The torch build comes from TORCH_INDEX: the CPU wheel by default. For a GPU host, build with a CUDA index of the
# PyTorch wheel server that matches the host's driver (docker build --build-arg TORCH_INDEX=…/whl/cuXXX) and run
# the inpaint service with --device cuda (or auto).
FROM python:3.11-slim AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY common common
COPY sim sim
COPY services services
COPY keyservo keyservo
COPY models models
RUN pip wheel --no-cache-dir --no-deps -w /wheels .

FROM python:3.11-slim
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libgl1 libgles2 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
COPY --from=wheel /wheels /wheels
# torch pinned first, from TORCH_INDEX (a plain `torch` from PyPI pulls a multi-GB CUDA build)
RUN pip install --no-cache-dir torch==2.13.0 --index-url ${TORCH_INDEX} \
    && pip install --no-cache-dir /wheels/keyservo-*.whl \
    && rm -rf /wheels
WORKDIR /work
ENTRYPOINT []
CMD ["keyservo", "--help"]
