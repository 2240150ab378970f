services:
  sparsebtf:
    build: { context: .., dockerfile: docker/Dockerfile }
    ports: ["127.0.0.1:8000:8000"]
    volumes: ["sparsebtf-data:/data"]
    environment:
      SPARSEBTF_TOKEN: ${SPARSEBTF_TOKEN:-}
volumes:
  sparsebtf-data: {}
