# PostgreSQL for den3d's fleet (docker/compose.yaml), from Debian's own postgresql package on the
# same base as den3d's image, so it builds where no registry serves postgres images.
#
#   docker/build.sh postgres      # -> den3d-postgres:15 (context: docker/postgres/)
#
# The server listens on 127.0.0.1 only (the fleet runs on the host network), on $PGPORT (5432
# here; the compose file sets 55432 so as not to clash with a PostgreSQL on the host). On first
# start, entrypoint.sh makes the cluster in $PGDATA with the superuser $POSTGRES_USER, password
# $POSTGRES_PASSWORD (scram-sha-256 over TCP) and the database $POSTGRES_DB.
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}

ARG PG_MAJOR=15
ENV PG_MAJOR=${PG_MAJOR} \
    PGDATA=/var/lib/postgresql/data \
    PGPORT=5432 \
    PATH=/usr/lib/postgresql/${PG_MAJOR}/bin:$PATH

# A network service: Debian's security updates too (a debootstrap base lists bookworm only).
# No documentation or translations installed, no service started during the install
# (policy-rc.d) and no cluster left from it: the cluster is made at first start, in the volume.
ARG DEBIAN_SECURITY_MIRROR=http://deb.debian.org/debian-security
RUN if ! grep -rqs bookworm-security /etc/apt/sources.list /etc/apt/sources.list.d/; then \
      echo "deb ${DEBIAN_SECURITY_MIRROR} bookworm-security main" >> /etc/apt/sources.list; fi \
    && printf 'path-exclude=/usr/share/%s/*\n' doc man locale > /etc/dpkg/dpkg.cfg.d/den3d-nodoc \
    && printf '#!/bin/sh\nexit 101\n' > /usr/sbin/policy-rc.d && chmod +x /usr/sbin/policy-rc.d \
    && apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
       "postgresql-${PG_MAJOR}" \
    && (pg_dropcluster "${PG_MAJOR}" main 2>/dev/null || true) \
    && apt-get clean && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin /usr/sbin/policy-rc.d \
    && mkdir -p "$PGDATA" /var/run/postgresql \
    && chown postgres:postgres "$PGDATA" /var/run/postgresql && chmod 700 "$PGDATA"

COPY entrypoint.sh /usr/local/bin/den3d-postgres
USER postgres
WORKDIR /var/lib/postgresql
VOLUME /var/lib/postgresql/data
# SIGINT: PostgreSQL's fast shutdown (SIGTERM would wait for every client to disconnect).
STOPSIGNAL SIGINT
HEALTHCHECK --interval=5s --timeout=3s --start-period=30s --retries=10 \
    CMD ["pg_isready", "-q", "-h", "127.0.0.1"]
ENTRYPOINT ["den3d-postgres"]
