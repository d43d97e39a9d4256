# One image for both services (docker-compose.yml): the backend (`til serve`) and the RT worker.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY rt_worker rt_worker
COPY backend backend
COPY frontend frontend
COPY maps maps
RUN pip install --no-cache-dir . && useradd --create-home til
USER til
# the numba cache lives in the image user's home; the first load of a run compiles once per container
ENV TIL_CACHE_DIR=/home/til/.cache/til
EXPOSE 8000 5555 5556
CMD ["til", "serve", "--host", "0.0.0.0", "--data", "/data"]
