# Test-only: a Zenoh router for tests/test_docker.py, where eclipse/zenoh cannot be pulled.
# zenoh-python (the eclipse-zenoh of the nullguard image) in router mode, zenohd's flags;
# tagged nullguard-test-router, never eclipse/zenoh. See zenohd.py.
ARG NULLGUARD_IMAGE=nullguard:0.1.0
FROM ${NULLGUARD_IMAGE}
COPY zenohd.py /opt/zenohd/zenohd.py
EXPOSE 7447
HEALTHCHECK NONE
ENTRYPOINT ["python", "/opt/zenohd/zenohd.py"]
CMD ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
