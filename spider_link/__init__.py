"""MAVLink link layer shared by the plant, the service and the lab tools: the codec —
framing (:mod:`spider_link.framing`: packets, secure signing, drop counts) and the messages
(:mod:`spider_link.messages`), both re-exported by :mod:`spider_link.codec` —, the UDP
transport (:mod:`spider_link.udp`), a reusable network-impairment layer
(:mod:`spider_link.netem`) and the impairing proxy built from the two
(:mod:`spider_link.proxy`)."""
