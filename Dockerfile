# One image for every keyservo service: `docker run keyservo keyservo run <service> --connect tcp/router:7447`.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libgl1 libgles2 libglib2.0-0 make \
    && rm -rf /var/lib/apt/lists/*
ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
WORKDIR /opt/keyservo
COPY pyproject.toml README.md ./
COPY common common
COPY services services
COPY keyservo keyservo
# torch pinned first: the CPU wheel (a plain `torch` pulls a multi-GB CUDA build)
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
    && pip install --no-cache-dir .
ENTRYPOINT []
CMD ["keyservo", "--help"]
