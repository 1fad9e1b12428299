# Test-only override (tests/test_docker.py): the router runs the test-only image
# nullguard-test-router (zenoh-python as a router, zenohd's flags: router/zenohd.py) because
# eclipse/zenoh cannot be pulled where the test runs. compose.yaml's `command:` is kept.
services:
  router:
    image: nullguard-test-router:${NULLGUARD_VERSION:-0.1.0}
