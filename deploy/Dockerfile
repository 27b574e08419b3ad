# The fetalfarm runtime image: `fetalfarm` (CLI and coordinator) and `fetalfarm-worker`.
#
# The binaries are built on the host (`cargo build --release`) and staged by
# `deploy/build-image.sh` into `rootfs/`. With a registry, the default base (Debian slim) is
# pulled; without one, build-image.sh builds on `scratch` and stages the binaries' shared
# libraries too (see docs/OPERATIONS.md).
ARG BASE=debian:bookworm-slim
FROM ${BASE}
COPY rootfs/ /
# An unprivileged user; /data (the coordinator's store) is writable by it.
USER 65534:65534
WORKDIR /data
ENV FETALFARM_COORDINATOR=http://coordinator:7070
EXPOSE 7070 9090
ENTRYPOINT ["/usr/local/bin/fetalfarm"]
CMD ["--help"]
