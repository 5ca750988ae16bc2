/*
 * spider-hil onboard relay (C99): sensors out as MAVLink 2, motor commands in, and the
 * onboard safety cuts. Platform independent: the transport is two callbacks (non-blocking
 * datagram send/receive), so the same code runs on the drone (UDP over Bluetooth PAN), in
 * the host build (POSIX UDP) and in the unit tests (a fake transport).
 *
 * Session (signed mode, docs/relay-session.md): the relay has no clock and no storage, so
 * MAVLink 2 signing alone cannot tell a recorded session of an earlier boot from a live
 * one. At init it takes a per-boot nonce N (cfg.boot_nonce) and stays LOCKED — every
 * HIL_ACTUATOR_CONTROLS dropped, motors off — sending a signed TIMESYNC request (tc1 = 0,
 * ts1 = N) every RELAY_CHALLENGE_TICKS until an authentic TIMESYNC response (tc1 != 0,
 * ts1 == N) arrives. That response's stream (sysid, compid, link id) and signature
 * timestamp T0 become the session: from then on only that stream's commands with a
 * signature timestamp > T0 are accepted. Unsigned mode has no session (never locked).
 */
#ifndef SPIDER_RELAY_H
#define SPIDER_RELAY_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "rsedu_hal_stub.h"

#define RELAY_TICK_US 5000u
#define RELAY_MOTOR_MAX 500
#define RELAY_MAX_DATAGRAM 1024
/** Locked: a session challenge (TIMESYNC request tc1 = 0, ts1 = N) every 20 ticks = 100 ms. */
#define RELAY_CHALLENGE_TICKS 20u
/** The nonce is a positive int64 (TIMESYNC.ts1): 1 .. 2^63 - 1. */
#define RELAY_NONCE_MASK 0x7FFFFFFFFFFFFFFFull

/** Send one datagram; returns bytes sent or < 0 (must not block). */
typedef int (*relay_send_fn)(void *ctx, const uint8_t *buf, size_t len);
/** Receive one datagram into buf; returns its length, 0 when none is waiting (must not
 *  block), < 0 on error. */
typedef int (*relay_recv_fn)(void *ctx, uint8_t *buf, size_t cap);

typedef struct {
    uint8_t system_id;            /**< our MAVLink system id (1) */
    uint8_t component_id;         /**< 1 (MAV_COMP_ID_AUTOPILOT1) */
    uint8_t key[32];              /**< MAVLink 2 signing secret */
    bool signing;                 /**< sign outgoing, require signed incoming (default) */
    uint8_t link_id;              /**< our signing link id */
    uint16_t cmd_timeout_ticks;   /**< no valid command for this long -> motors cut (10 = 50 ms) */
    uint32_t max_flight_ticks;    /**< armed longer than this -> motors cut (4000 = 20 s) */
    float max_tilt_arm_rad;       /**< tilt above this when arming -> refused, cut (10 deg) */
    float max_horiz_acc_mps2;     /**< horizontal specific force above this -> cut (6; 0 off) */
    uint8_t horiz_acc_ticks;      /**< ... for this many ticks in a row (4 = 20 ms: not an impact) */
    float omega_sq_max;           /**< controls = omega^2 / omega_sq_max (13840.8 * 500) */
    float omega_sq_per_cmd;       /**< omega^2 = omega_sq_per_cmd * motors_speed (13840.8) */
    /** Per-boot random value for the session nonce (signed mode), filled by the port before
     *  relay_init: the relay uses its low 63 bits as N; if they are 0 it never sends a
     *  challenge and stays locked (refuses to fly). It MUST be fresh, unpredictable entropy
     *  on every boot — on the drone, relay_port.c mixes sensor noise (IMU/ADC/pressure LSBs
     *  of many samples) with a free-running timer/counter through a hash; a constant, a
     *  build-time value or anything kept across boots re-opens the replay attack. The host
     *  build reads /dev/urandom; the unit tests choose fixed values. */
    uint64_t boot_nonce;
    relay_send_fn send;
    relay_recv_fn recv;
    /** Optional: called after a received datagram that held an authentic packet (the host
     *  build learns its peer's address from it). */
    void (*on_authentic)(void *ctx);
    void *io_ctx;
} relay_config_t;

typedef enum { RELAY_DISARMED = 0, RELAY_ARMED = 1, RELAY_CUT = 2 } relay_mode_t;

/* Why the motors were cut (bits of relay_t.cut_reason; HEARTBEAT custom_mode bits 8..15). */
#define RELAY_CUT_LINK_TIMEOUT 0x01u
#define RELAY_CUT_NOT_LEVEL 0x02u
#define RELAY_CUT_MAX_FLIGHT_TIME 0x04u
#define RELAY_CUT_HORIZ_ACC 0x08u

/* Status bits as reported: SERVO_OUTPUT_RAW.port = mode (bits 0-1) | cut_reason << 2
 * (bits 2-5) | RELAY_STATUS_LOCKED (bit 6); HEARTBEAT.custom_mode = mode (bits 0-1) |
 * RELAY_STATUS_LOCKED (bit 6) | cut_reason << 8 (bits 8-15). */
#define RELAY_STATUS_LOCKED 0x40u /**< no session yet: commands dropped, motors off */

typedef struct {
    uint32_t rx_datagrams, rx_packets, parse_errors;
    uint32_t unsigned_dropped, bad_signature, replayed;
    uint32_t cmd_accepted, cmd_invalid, cmd_stale;
    uint32_t tx_datagrams, tx_errors, timesync_replies;
    uint32_t cmd_locked;          /**< authentic commands dropped: no session yet */
    uint32_t cmd_outside_session; /**< authentic commands dropped: not the session's stream,
                                       or signature timestamp <= T0 */
    uint32_t challenge_sent;      /**< TIMESYNC challenges (tc1 = 0, ts1 = N) sent */
    uint32_t challenge_bad;       /**< authentic TIMESYNC responses whose ts1 != N (ignored) */
    uint32_t own_dropped;         /**< authentic packets with our own (sysid, compid): a
                                       reflection of what we sent, never acted on */
} relay_stats_t;

typedef struct {
    relay_config_t cfg;
    relay_mode_t mode;
    uint8_t cut_reason;
    uint32_t tick;
    uint32_t armed_since_tick;
    uint32_t last_cmd_tick;
    bool have_cmd;
    uint64_t last_cmd_time_usec;
    float controls[4];
    bool cmd_armed;
    uint64_t rx_sign_ts[4];       /**< newest authentic signing timestamp per stream */
    uint8_t rx_sign_key[4][3];    /**< stream = (sysid, compid, link id) */
    uint8_t n_streams;
    uint64_t tx_sign_ts;
    uint32_t flow_ticks;          /**< ticks integrated into flow_int since the last sample */
    float flow_int[2], gyro_int[3];
    int16_t motors[4];            /**< the last motors_speed written */
    uint8_t horiz_acc_count;      /**< consecutive ticks above max_horiz_acc_mps2 */
    uint8_t reported_status;      /**< the SERVO_OUTPUT_RAW.port last sent */
    bool locked;                  /**< signed mode, no session yet */
    uint64_t nonce;               /**< N of this boot (0: none, stays locked) */
    uint64_t session_ts;          /**< T0: signature timestamp of the unlocking response */
    uint8_t session_key[3];       /**< the session's stream (sysid, compid, link id) */
    uint32_t session_tick;        /**< tick at which the session was established */
    relay_stats_t stats;
} relay_t;

/** Defaults of SPEC §9 (50 ms, 20 s, 10 deg, 6 m/s^2, 0..500); signing on, key zero, boot
 *  nonce 0 (the port must set it, or the relay stays locked). */
void relay_default_config(relay_config_t *cfg);
/** Start (a boot) the relay: disarmed, motors off; signed: locked, nonce from cfg.boot_nonce,
 *  every stream forgotten. */
void relay_init(relay_t *r, const relay_config_t *cfg);
/** One 5 ms tick: receive, decide, write motors_speed, send sensors. */
void relay_step(relay_t *r, const HAL_acquisition_t *acq, HAL_command_t *cmd);
/** The motor command 0..500 for a normalised control omega^2/omega_max^2. */
int16_t relay_motor_cmd(const relay_config_t *cfg, float control);
/** SERVO_OUTPUT_RAW.port as reported now (mode, cut reasons, RELAY_STATUS_LOCKED). */
uint8_t relay_status_port(const relay_t *r);
/** Verify a received MAVLink 2 signature (verify first, constant time); 1 ok, 0 bad. */
int relay_signature_ok(const uint8_t key[32], const uint8_t *frame, size_t len);
/** The relay used by RSEDU_control (set up with relay_init before the firmware starts). */
extern relay_t g_relay;

#endif
