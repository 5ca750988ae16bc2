# spider-hil onboard relay (C99). MAVLink headers are generated here, at build time, by
# pymavlink's own mavgen from its bundled common.xml: nothing generated is committed.
#   make -C firmware test            build and run the relay's unit tests (host gcc)
#   make -C firmware host            POSIX host build of the relay (UDP, stub HAL)
#   make -C firmware test-arm        the unit tests cross-built for 32-bit ARM (the drone's
#                                    CPU), run under qemu-arm; one line and success when
#                                    arm-linux-gnueabi-gcc or qemu-arm is missing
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

ARM_CC   ?= arm-linux-gnueabi-gcc
QEMU_ARM ?= qemu-arm

.PHONY: all test host headers clean test-arm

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

# MAVLINK_ALIGNED_FIELDS=0: the generated accessors copy byte by byte (fields of packed
# mavlink_message_t are not aligned; 8-byte loads from them trap on ARM).
# Then the host build for ARM, run under qemu-arm and flown a little by tests/arm_smoke.py.
test-arm: $(MAVHDR)
	@if ! command -v $(ARM_CC) >/dev/null 2>&1 || ! command -v $(QEMU_ARM) >/dev/null 2>&1; then \
	  echo "test-arm: NOT RUN: $(ARM_CC) or $(QEMU_ARM) not found (apt: gcc-arm-linux-gnueabi qemu-user)"; \
	else \
	  $(ARM_CC) $(CFLAGS) -DMAVLINK_ALIGNED_FIELDS=0 -static $(INC) -o $(BUILD)/test_relay_arm \
	    $(SRC) tests/test_relay.c -lm && $(QEMU_ARM) $(BUILD)/test_relay_arm && \
	  $(ARM_CC) $(CFLAGS) -DMAVLINK_ALIGNED_FIELDS=0 -D_POSIX_C_SOURCE=200809L -static $(INC) \
	    -o $(BUILD)/relay_host_arm $(SRC) host/relay_host.c -lm && \
	  $(PYTHON) tests/arm_smoke.py $(BUILD)/relay_host_arm $(QEMU_ARM); \
	fi

clean:
	rm -rf $(BUILD)
