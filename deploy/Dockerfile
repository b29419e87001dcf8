# The `swarm` CLI in a container: every command of the README (`docker run IMAGE sim`, `agent`,
# `router`, `record`, ...), run as an unprivileged user.
#
# The build context holds the wheels, so the build needs no package index: wheels/ those of all
# the runtime dependencies, project/ the project's own (deploy/wheelhouse.sh CONTEXT makes both).
# `make image` does it all on a machine with no container registry (the local debootstrap base,
# deploy/base-image.sh); on the internet the official Python image is the default base:
#
#   deploy/wheelhouse.sh ctx && docker build -f deploy/Dockerfile -t bayesian-rendezvous/swarm ctx
#
# Either base works: the venv is made by whichever `python3` is on PATH (/usr/local/bin in the
# official image, /usr/bin in Debian's), and both are CPython 3.11 on glibc, as the wheels are.
ARG BASE=python:3.11-slim

# the dependencies, in a venv of their own stage (they change far less often than the project);
# without the test suites numpy, scipy and matplotlib ship (about 55 MB; nothing imports them)
FROM ${BASE} AS deps
LABEL bayesian-rendezvous.stage=build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_INPUT=1 PIP_ROOT_USER_ACTION=ignore
COPY wheels/ /tmp/wheels/
RUN python3 -m venv /opt/swarm \
 && /opt/swarm/bin/pip install --quiet --no-index /tmp/wheels/*.whl \
 && cd /opt/swarm/lib/python3.11/site-packages \
 && find numpy scipy matplotlib mpl_toolkits -depth -type d -name tests -exec rm -rf {} +

# the venv the image runs: the dependencies without the installers and the activate scripts
FROM deps AS runtime
RUN /opt/swarm/bin/pip uninstall --quiet --yes pip setuptools \
 && rm -f /opt/swarm/bin/activate* /opt/swarm/bin/Activate.ps1

# the project into the same venv, and the plugin packages EXTRA_PACKAGES names (distribution names, from
# the context's extra/ wheels: deploy/wheelhouse.sh with EXTRA_PACKAGES; e.g. swarm-example-plugins); their
# files (as their RECORDs list them: packages, compiled bytecode, metadata, entry points, the `swarm`
# script) are gathered under /out, so that a change of the project makes a small layer of its own
FROM deps AS project
ARG EXTRA_PACKAGES=""
COPY project/ /tmp/project/
COPY extra/ /tmp/extra/
RUN /opt/swarm/bin/pip install --quiet --no-index --no-deps /tmp/project/*.whl \
 && if [ -n "$EXTRA_PACKAGES" ]; then /opt/swarm/bin/pip install --quiet --no-index --find-links /tmp/extra --find-links /tmp/wheels $EXTRA_PACKAGES; fi \
 && /opt/swarm/bin/pip check \
 && /opt/swarm/bin/swarm --version \
 && /opt/swarm/bin/python -c "import importlib.metadata as md, os, shutil, sys; \
[(os.makedirs(os.path.dirname('/out' + p), exist_ok=True), shutil.copy2(p, '/out' + p)) \
 for d in ['bayesian-rendezvous-swarm', *sys.argv[1:]] \
 for p in (os.path.normpath(md.distribution(d).locate_file(f)) for f in md.distribution(d).files) if os.path.isfile(p)]" $EXTRA_PACKAGES \
 && test -x /out/opt/swarm/bin/swarm

FROM ${BASE}
ARG VERSION=unknown
LABEL org.opencontainers.image.title="bayesian-rendezvous-swarm" \
      org.opencontainers.image.description="Bayesian rendezvous (Gowal & Martinoli, IROS 2011) for robot swarms on Eclipse Zenoh" \
      org.opencontainers.image.version="${VERSION}" \
      org.opencontainers.image.licenses="Apache-2.0"
RUN useradd --uid 10001 --user-group --create-home --home-dir /home/swarm --shell /usr/sbin/nologin swarm
ENV PATH=/opt/swarm/bin:$PATH \
    LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1
USER 10001:10001
WORKDIR /home/swarm
ENTRYPOINT ["swarm"]
CMD ["--help"]
# last, so that the steps above stay cached: the dependencies' venv, then the project's own files
COPY --from=runtime /opt/swarm /opt/swarm
COPY --from=project /out/ /
