# The router image for machines that can pull: the public Eclipse Zenoh router, pinned to the version of
# eclipse-zenoh the services use. (`make images` builds the project's Python router under the same tag
# where nothing can be pulled; compose.yaml is the same on both paths.)
ARG ZENOH_IMAGE=eclipse/zenoh:1.10.2
FROM ${ZENOH_IMAGE}
# no root inside the container: zenohd writes nothing, and 7447 needs no privilege; the uid every image runs as,
# which owns the secrets it reads (services/router/credentials.py CONTAINER_UID)
USER 10001:10001
