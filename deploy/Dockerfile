# dmg-server image: slim, non-root, the motion index mounted (or built at start from a mounted
# dataset). Build from the repository root:
#   docker build -f deploy/Dockerfile -t dmg-server:0.1.0 .
# Run (README "Deployment"):
#   docker run -p 50051:50051 -p 8081:8081 -v $PWD/index:/index:ro \
#     -v $PWD/tls:/tls:ro -v $PWD/tokens:/tokens:ro dmg-server:0.1.0 \
#     --index /index/dmg.dmgidx --tls-cert /tls/tls.crt --tls-key /tls/tls.key \
#     --tokens /tokens/tokens.txt

# ---- build: a wheel of this project and its dependencies in a virtual environment ----------
FROM python:3.11-slim-bookworm AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY dmg ./dmg
COPY server ./server
COPY clients ./clients
COPY proto ./proto
RUN python -m venv /opt/dmg && /opt/dmg/bin/pip install --no-compile . \
    && /opt/dmg/bin/python -m compileall -q /opt/dmg/lib

# ---- run: the environment alone, as an unprivileged user ---------------------------------
FROM python:3.11-slim-bookworm
LABEL org.opencontainers.image.title="dmg-server" \
      org.opencontainers.image.description="Dynamic Motion Graphs in-betweening over gRPC"
RUN groupadd --system --gid 10001 dmg \
    && useradd --system --uid 10001 --gid dmg --no-create-home --shell /usr/sbin/nologin dmg
COPY --from=build /opt/dmg /opt/dmg
# The index cache of --data (a dataset indexed at start) and temporary files go to volumes
# in Kubernetes (the root filesystem is read-only there); these defaults work without them.
# NUMBA_CACHE_DIR: the index build's compiled kernels are cached there, not beside the
# read-only package.
ENV PATH=/opt/dmg/bin:$PATH PYTHONUNBUFFERED=1 DMG_CACHE=/cache MPLBACKEND=Agg \
    NUMBA_CACHE_DIR=/tmp/numba
RUN mkdir -p /cache /index && chown dmg:dmg /cache
USER 10001:10001
# 50051 gRPC (TLS in production), 8081 plaintext health for probes, 9100 metrics.
EXPOSE 50051 8081 9100
ENTRYPOINT ["dmg-server"]
CMD ["--index", "/index/dmg.dmgidx", "--host", "0.0.0.0", "--health-port", "8081"]
