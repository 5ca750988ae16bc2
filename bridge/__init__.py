"""The flight bridge service: 5 ms loop, pluggable backends, Zenoh API, supervisor,
flight recorder."""
