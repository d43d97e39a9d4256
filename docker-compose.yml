# Lab deployment: the backend (REST/WebSocket console) and the real-time worker, see DESIGN.md §1.
# Both run the image `til:latest`, built from this repository (no Dockerfile yet: build and tag it
# yourself until one lands, e.g. `docker build -t til:latest .`).
# `til serve` comes with the backend issue; the worker serves ZeroMQ commands on 5555 and pushes
# trace blocks on 5556 (bound to all interfaces inside its container, reachable only on the til network).

services:
  backend:
    image: til:latest
    command: ["til", "serve"]
    ports:
      - "8000:8000"
    volumes:
      - ./data:/data
    networks:
      - til

  rt_worker:
    image: til:latest
    command: ["til", "worker", "--serve", "--command-address", "tcp://0.0.0.0:5555",
              "--trace-address", "tcp://0.0.0.0:5556"]
    # the 4 kHz loop busy-waits on a pinned core and raises its own scheduling priority
    cap_add:
      - SYS_NICE
    cpuset: "1"
    depends_on:
      - backend
    networks:
      - til

networks:
  til: {}
