# The service alone:
#   docker compose -f docker/compose.yaml up
# The service on a Dask cluster (a scheduler, two workers and the service):
#   SPARSEBTF_DASK_SCHEDULER=tcp://scheduler:8786 docker compose -f docker/compose.yaml --profile dask up
# The workers read the jobs' working stores from the shared volume at the same path as the
# service, so only batch results travel over the network.
x-image: &image
  build: { context: .., dockerfile: docker/Dockerfile }
  image: sparsebtf:latest
  volumes: ["sparsebtf-data:/data"]

services:
  sparsebtf:
    <<: *image
    ports: ["127.0.0.1:8000:8000"]
    environment:
      SPARSEBTF_TOKEN: ${SPARSEBTF_TOKEN:-}
      SPARSEBTF_DASK_SCHEDULER: ${SPARSEBTF_DASK_SCHEDULER:-}

  scheduler:
    <<: *image
    profiles: [dask]
    command: [".venv/bin/dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]

  worker-1: &worker
    <<: *image
    profiles: [dask]
    command: [".venv/bin/dask", "worker", "tcp://scheduler:8786", "--nthreads", "1", "--no-dashboard"]
    depends_on: [scheduler]

  worker-2: *worker

volumes:
  sparsebtf-data: {}
