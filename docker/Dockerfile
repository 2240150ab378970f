# The service with PoCL's CPU OpenCL device; installs exactly as the README's quick start does.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends make && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY . /app
RUN make .venv/.installed
ENV SPARSEBTF_DATA=/data
VOLUME /data
EXPOSE 8000
CMD ["make", "serve", "HOST=0.0.0.0"]
