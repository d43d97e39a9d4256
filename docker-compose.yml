# Lab deployment (DESIGN 1): the backend (REST/WebSocket console, catalog, archives) and the real-time
# worker as two services from one image (Dockerfile). The backend reaches the worker over ZeroMQ on the
# compose network; only the console's port 8000 is published. First start: the admin token is written to
# ./data/admin-token (mode 0600).

services:
  backend:
    build: .
    image: til:latest
    command: ["til", "serve", "--host", "0.0.0.0", "--data", "/data",
              "--worker-command-address", "tcp://rt_worker:5555",
              "--worker-trace-address", "tcp://rt_worker:5556"]
    ports:
      - "8000:8000"
    volumes:
      - ./data:/data
    depends_on:
      - rt_worker
    networks:
      - til

  rt_worker:
    image: til:latest
    command: ["til", "worker", "--serve", "--command-address", "tcp://0.0.0.0:5555",
              "--trace-address", "tcp://0.0.0.0:5556"]
    # the 4 kHz loop busy-waits on a core of its own (cpuset; keep it off the backend's cores with the
    # backend's own cpuset on a bigger host) and may raise its scheduling priority (SYS_NICE: chrt/SCHED_FIFO)
    cap_add:
      - SYS_NICE
    cpuset: "1"
    ulimits:
      rtprio: 99
      memlock: -1
    networks:
      - til

networks:
  til: {}
