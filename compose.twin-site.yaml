# The twin's site of a two-site deployment (docs/deployment.md, "Two sites linked router to router"): the edge
# site runs compose.yaml's router, PT, RSUs and vehicle agents; this site runs its own router, linked to the
# edge's, with the twin and the orchestrator. Weight blobs and snapshots cross the link; decisions stay at the edge.
#
#   edge site:  TWINLOOP_ZENOH_BIND=0.0.0.0 docker compose -p edge up -d --scale vehicle_agent=3 \
#                   router pt_simulator rsu_server vehicle_agent
#   twin site:  TWINLOOP_EDGE_ROUTER=tls/edge.example.org:7447 \
#                   docker compose -p twin -f compose.yaml -f compose.twin-site.yaml up -d router digital_twin orchestrator
#
# Both sites use one secrets folder (`TWINLOOP_ROUTER_NAMES=edge.example.org make secrets`: the edge router's
# certificate must carry the name the twin's router reaches it by; copy secrets/zenoh and secrets/rest_token to the
# other site, never secrets/zenoh-ca: the authority's key stays where certificates are issued). This site's router
# takes router-twin-site.json5: over the link it admits only what the edge's roles may send (and the edge's router
# only what this site's may). Needs Compose 2.24.4 or later (!override).
services:
  router:                     # links to the edge's router (zenohd's -e), retrying until it answers and whenever lost
    command: ["-c", "/run/secrets/zenoh_router.json5", "--rest-http-port", "none",
              "-e", "${TWINLOOP_EDGE_ROUTER:?set TWINLOOP_EDGE_ROUTER to the edge site's router, e.g. tls/edge.example.org:7447}"]

  orchestrator:
    environment:
      # the PT is at the other site: its token gone is more likely a cut link than a lost PT (the run goes on
      # at the edge); end the run only after this long
      TWINLOOP_PT_LOST_AFTER_S: ${TWINLOOP_PT_LOST_AFTER_S:-3600}
    depends_on: !override     # the PT and the RSUs are at the edge site: only the twin is here to wait for
      digital_twin: {condition: service_healthy}

secrets:
  zenoh_router: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/router-twin-site.json5"}
