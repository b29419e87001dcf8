# The real Zenoh router (zenohd, built once per machine by `make zenohd`) in a container, for
# `swarm compose --router zenohd`. The build context holds only the binary (make zenohd-image).
# zenohd is built on the host against glibc: the base must be a glibc system of the same or a
# newer release (Debian bookworm here, the base of the project's image).
ARG BASE=debian:bookworm-slim
FROM ${BASE}
ARG VERSION=unknown
LABEL org.opencontainers.image.title="bayesian-rendezvous-zenohd" org.opencontainers.image.version="${VERSION}"
COPY zenohd /usr/local/bin/zenohd
RUN useradd --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin zenohd \
 && /usr/local/bin/zenohd --help >/dev/null
USER 10001:10001
ENTRYPOINT ["zenohd"]
