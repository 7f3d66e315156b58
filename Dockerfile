# posetrack: the HTTP/WebSocket service in a small image.
# Build: docker build -t posetrack .
# Run:   docker run -p 8080:8080 -v posetrack-data:/data posetrack

FROM rust:1.95-bookworm AS build
WORKDIR /src
# No debug info in the image's binary (the repository's release profile keeps it for profiling).
ENV CARGO_PROFILE_RELEASE_DEBUG=0
# Dependencies first, so that source edits do not rebuild them.
COPY Cargo.toml Cargo.lock ./
RUN mkdir -p src benches && echo 'fn main() {}' > src/main.rs && touch src/lib.rs \
    && for b in $(sed -n '/^\[\[bench\]\]/,/^name/s/^name = "\(.*\)"/\1/p' Cargo.toml); do \
         echo 'fn main() {}' > benches/$b.rs; done \
    && cargo build --release --locked --bin posetrack \
    && rm -rf src benches
COPY src src
COPY migrations migrations
COPY benches benches
RUN touch src/main.rs src/lib.rs && cargo build --release --locked --bin posetrack

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /app posetrack \
    && mkdir -p /data /app && chown posetrack /data
WORKDIR /app
COPY --from=build /src/target/release/posetrack /usr/local/bin/posetrack
COPY static /app/static
ENV POSETRACK_DB=/data/posetrack.db \
    POSETRACK_BIND=0.0.0.0:8080 \
    POSETRACK_STATIC=/app/static
VOLUME ["/data"]
EXPOSE 8080
USER posetrack
# SIGTERM (docker stop) shuts down gracefully.
CMD ["posetrack", "serve"]
