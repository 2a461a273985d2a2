# ursa's container image: `docker build -f deploy/Dockerfile -t ursa:0.1.0 .` from the
# repository root. Multi-stage: the dependencies compile in their own cached layer
# (cargo-chef), the runtime image holds the binary, ONNX Runtime's library and the three
# converted models, and nothing else. Everything comes from crates.io, PyPI and Debian.

FROM rust:1.95-bookworm AS chef
RUN cargo install cargo-chef --locked --version ^0.1
WORKDIR /src

# The dependency graph only: changes to ursa's own sources do not invalidate the next layer.
FROM chef AS planner
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

FROM chef AS builder
COPY --from=planner /src/recipe.json recipe.json
RUN cargo chef cook --release --recipe-path recipe.json
COPY . .
RUN cargo build --release --bin ursa

# ONNX Runtime's shared library and the models, made as `make models` makes them.
FROM python:3.11-slim-bookworm AS models
WORKDIR /src
COPY Makefile ./
COPY scripts ./scripts
RUN apt-get update && apt-get install -y --no-install-recommends make && rm -rf /var/lib/apt/lists/*
RUN make models PYTHON=python3 && cp var/onnxruntime/libonnxruntime.so.* /src/libonnxruntime.so

FROM debian:bookworm-slim AS runtime
# glibc and libstdc++ for libonnxruntime.so; CA certificates for S3 and PostgreSQL over TLS.
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates libstdc++6 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/ursa ursa \
    && mkdir -p /var/lib/ursa && chown ursa /var/lib/ursa
COPY --from=builder /src/target/release/ursa /usr/local/bin/ursa
COPY --from=models /src/libonnxruntime.so /opt/ursa/libonnxruntime.so
COPY --from=models /src/var/models /opt/ursa/models
ENV URSA_DATA_DIR=/var/lib/ursa \
    URSA_MODELS_DIR=/opt/ursa/models \
    URSA_ONNXRUNTIME_LIB=/opt/ursa/libonnxruntime.so \
    URSA_HTTP_ADDR=0.0.0.0:8080 \
    URSA_GRPC_ADDR=0.0.0.0:50051 \
    URSA_LOG_FORMAT=json
USER ursa
EXPOSE 8080 50051
ENTRYPOINT ["/usr/local/bin/ursa"]
CMD ["serve"]
