# Lab deployment (DESIGN 1): the backend (REST/WebSocket console, catalog, archives) and the real-time
# worker as two services from one image (Dockerfile). The worker sits on an internal network that only the
# backend joins (no route out, nothing published), and even there it answers only the holder of the link's
# CURVE keys (the worker-keys volume, made 0700 by whichever service starts first). Only the console's port
# 8000 is published. First start: the admin token is written to ./data/admin-token (mode 0600).

services:
  backend:
    build: .
    image: til:latest
    command: ["til", "serve", "--host", "0.0.0.0", "--data", "/data",
              "--worker-command-address", "tcp://rt_worker:5555",
              "--worker-trace-address", "tcp://rt_worker:5556"]
    environment:
      TIL_WORKER_KEYS_DIR: /keys
    ports:
      - "8000:8000"
    volumes:
      - ./data:/data
      - worker-keys:/keys
    depends_on:
      - rt_worker
    networks:
      - console
      - worker

  rt_worker:
    image: til:latest
    command: ["til", "worker", "--serve", "--keys", "/keys", "--lock-file", "/tmp/til-worker.lock",
              "--command-address", "tcp://0.0.0.0:5555", "--trace-address", "tcp://0.0.0.0:5556"]
    volumes:
      - worker-keys:/keys
    # the 4 kHz loop busy-waits on a core of its own (cpuset; keep it off the backend's cores with the
    # backend's own cpuset on a bigger host) and may raise its scheduling priority (SYS_NICE: chrt/SCHED_FIFO)
    cap_add:
      - SYS_NICE
    cpuset: "1"
    ulimits:
      rtprio: 99
      memlock: -1
    networks:
      - worker

networks:
  console: {}
  worker:
    internal: true

volumes:
  worker-keys: {}
