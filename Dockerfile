# One image for both services (docker-compose.yml): the backend (`til serve`) and the RT worker.
FROM node:20-slim AS console
WORKDIR /frontend
COPY frontend/package.json frontend/package-lock.json ./
RUN npm ci --no-audit --no-fund

FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY rt_worker rt_worker
COPY backend backend
COPY til_cli til_cli
COPY frontend frontend
COPY --from=console /frontend/node_modules frontend/node_modules
COPY maps maps
# editable: the package finds maps/ and frontend/ beside itself, as in a checkout
RUN pip install --no-cache-dir -e . && useradd --create-home til
USER til
# the numba cache lives in the image user's home, filled at build time: a container's first run loads it
# (numba recompiles by itself when the host's CPU differs from the builder's)
ENV TIL_CACHE_DIR=/home/til/.cache/til
RUN til warm
EXPOSE 8000 5555 5556
CMD ["til", "serve", "--host", "0.0.0.0", "--data", "/data"]
