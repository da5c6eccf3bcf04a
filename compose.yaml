# The pipeline spread over containers around one Zenoh router.
#   docker compose up            # every service, recorder included
# Each service joins the router as a peer; put inpaint on a GPU host by running only it there with
#   keyservo run inpaint --connect tcp/<router-host>:7447
x-service: &service
  image: keyservo:latest
  build: .
  depends_on: [router]
  restart: unless-stopped

services:
  router:
    image: eclipse/zenoh:1.0.0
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
    command: ["keyservo", "run", "inpaint", "--connect", "tcp/router:7447"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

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
