# spider-hil onboard relay (C99). MAVLink headers are generated here, at build time, by
# pymavlink's own mavgen from its bundled common.xml: nothing generated is committed.
#   make -C firmware test            build and run the relay's unit tests (host gcc)
#   make -C firmware host            POSIX host build of the relay (UDP, stub HAL)
#   make -C firmware BUILD=/tmp/x    build somewhere else
PYTHON ?= $(firstword $(wildcard ../.venv/bin/python) python3)
BUILD  ?= build
CC     ?= gcc
CFLAGS ?= -std=c99 -O1 -Wall -Wextra -Werror -Wno-address-of-packed-member
MAVDIR := $(BUILD)/mavlink
MAVHDR := $(MAVDIR)/common/mavlink.h
INC    := -Iinclude -Isrc -I$(MAVDIR)
SRC    := src/relay.c
HDRS   := src/relay.h include/rsedu_hal_stub.h

.PHONY: all test host headers clean

all: test host

headers: $(MAVHDR)

$(MAVHDR):
	@mkdir -p $(MAVDIR)
	$(PYTHON) -m pymavlink.tools.mavgen --lang=C --wire-protocol=2.0 --output=$(MAVDIR) \
	  "$$($(PYTHON) -c 'import os, pymavlink; print(os.path.join(os.path.dirname(pymavlink.__file__), "dialects", "v20", "common.xml"))')" >/dev/null

$(BUILD)/test_relay: $(SRC) tests/test_relay.c $(HDRS) $(MAVHDR)
	$(CC) $(CFLAGS) $(INC) -o $@ $(SRC) tests/test_relay.c -lm

$(BUILD)/relay_host: $(SRC) host/relay_host.c $(HDRS) $(MAVHDR)
	$(CC) $(CFLAGS) -D_POSIX_C_SOURCE=200809L $(INC) -o $@ $(SRC) host/relay_host.c -lm

test: $(BUILD)/test_relay
	$(BUILD)/test_relay

host: $(BUILD)/relay_host

clean:
	rm -rf $(BUILD)
