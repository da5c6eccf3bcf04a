# The pipeline spread over containers around one Zenoh router.
#   docker compose up            # every service, recorder included
# Each service joins the router as a peer. The image's torch is the CPU build, so inpaint runs with --device cpu
# and reserves no GPU. To put inpaint on a GPU host: build the image there with a CUDA torch
# (docker build --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cuXXX -t keyservo:gpu .) and run only it:
#   docker run --gpus all keyservo:gpu keyservo run inpaint --device cuda --connect tcp/<router-host>:7447
# tests/test_compose.py runs every command below for real (router on loopback) and checks the router's tag.
x-service: &service
  image: keyservo:latest
  build: .
  depends_on: [router]
  restart: unless-stopped

services:
  router:
    image: eclipse/zenoh:1.10.2        # the eclipse-zenoh version the Python services use
    command: ["--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]

  robot_sim:
    <<: *service
    command: ["keyservo", "run", "robot_sim", "--connect", "tcp/router:7447", "--profile", "panda-3j5kp"]

  camera:
    <<: *service
    command: ["keyservo", "run", "camera", "--connect", "tcp/router:7447", "--profile", "panda-3j5kp", "--no-markers",
              "--occluder", "small"]

  inpaint:
    <<: *service
    command: ["keyservo", "run", "inpaint", "--connect", "tcp/router:7447", "--device", "cpu"]

  detect:
    <<: *service
    command: ["keyservo", "run", "detect", "--connect", "tcp/router:7447", "--profile", "panda-3j5kp",
              "--backend", "learned", "--input", "inpaint"]

  track:
    <<: *service
    command: ["keyservo", "run", "track", "--connect", "tcp/router:7447", "--profile", "panda-3j5kp"]

  servo:
    <<: *service
    command: ["keyservo", "run", "servo", "--connect", "tcp/router:7447", "--profile", "panda-3j5kp"]

  recorder:
    <<: *service
    command: ["keyservo", "run", "recorder", "--connect", "tcp/router:7447", "--out", "/runs/session.mcap"]
    volumes: ["./runs:/runs"]
