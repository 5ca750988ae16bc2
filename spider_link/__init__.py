"""MAVLink link layer shared by the plant, the service and the lab tools: codec (with
secure signing), UDP transport and a reusable network-impairment layer."""
