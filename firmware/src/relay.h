/*
 * spider-hil onboard relay (C99): sensors out as MAVLink 2, motor commands in, and the
 * onboard safety cuts. Platform independent: the transport is two callbacks (non-blocking
 * datagram send/receive with an opaque address), so the same code runs on the drone (UDP
 * over Bluetooth PAN), in the host build (POSIX UDP) and in the unit tests (a fake
 * transport).
 *
 * Session (signed mode, docs/relay-session.md): the relay has no clock and no storage, so
 * MAVLink 2 signing alone cannot tell a recorded session of an earlier boot from a live
 * one. At init it takes a per-boot nonce N (cfg.boot_nonce) and stays LOCKED — every
 * HIL_ACTUATOR_CONTROLS dropped, motors off — sending a signed TIMESYNC request (tc1 = 0,
 * ts1 = N) every RELAY_CHALLENGE_TICKS until an authentic TIMESYNC response (tc1 != 0,
 * ts1 == N) arrives. That response's stream (sysid, compid, link id) and signature
 * timestamp T0 become the session: from then on only that stream's commands with a
 * signature timestamp > T0 are accepted. Unsigned mode has no session (never locked).
 *
 * Control authority (docs/protocol.md "Control authority: one controller per vehicle"):
 * the relay has one OWNER = (source address, sysid, compid, signing link id). Signed, the
 * sender of the unlocking response is the owner; unsigned, the first valid
 * HIL_ACTUATOR_CONTROLS of a free relay claims it. Commands move the motors only from the
 * owner; the sensor stream goes to the owner's address only (while free: to the address
 * that last sent an authentic packet, challenges included). Anyone else's command is
 * counted (cmd_not_owner) and answered with a control report (COMMAND_ACK of
 * RELAY_CONTROL_REPORT_COMMAND naming the owner, at most one per RELAY_REPORT_TICKS); its
 * HEARTBEAT with our HEARTBEAT and a report; its TIMESYNC requests as usual. A kill
 * (COMMAND_LONG ARM_DISARM, param1 0, param2 21196) from any key holder cuts at once
 * (RELAY_CUT_KILL, latched until the owner's next disarmed command). An owner whose motors
 * are not armed and who is silent for RELAY_RELEASE_TICKS is released; signed, the relay
 * then re-locks with a fresh nonce derived from the boot nonce (relay_derive_nonce).
 *
 * Streams: RELAY_STREAMS slots of (sysid, compid, link id) -> newest timestamp. When they
 * are full, the least recently used one that is not the owner's is evicted; its timestamp
 * raises a floor below which no new stream is accepted (replay protection for evicted
 * streams), and a new stream older than the newest authentic timestamp minus
 * RELAY_NEW_STREAM_MAX_AGE (60 s) is refused as well.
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

/** Control reports: at most one per 20 ticks = 100 ms (REPORT_MIN_INTERVAL_S). */
#define RELAY_REPORT_TICKS 20u
/** An owner with motors not armed, silent this long (2 s), is released (OWNER_RELEASE_S). */
#define RELAY_RELEASE_TICKS 400u
/** Stream slots (sysid, compid, link id); LRU eviction, never the owner's. */
#define RELAY_STREAMS 8
/** A new stream's first timestamp may be at most this much older than the newest
 *  authentic one (10 us units: 60 s; spider_link.codec.NEW_STREAM_MAX_AGE). */
#define RELAY_NEW_STREAM_MAX_AGE 6000000ull
/** COMMAND_ACK.command of a control report (MAV_CMD_USER_2, spider_link.control). */
#define RELAY_CONTROL_REPORT_COMMAND 31011u
/** The kill: COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (400), param1 0, param2 21196. */
/** COMMAND_LONG MAV_CMD_USER_3 from the owner, motors not armed: release the relay at once
 *  (spider_link.control.release_command). */
#define RELAY_RELEASE_COMMAND 31012u
#define RELAY_KILL_COMMAND 400u
#define RELAY_KILL_MAGIC 21196.0f

/** An opaque datagram address, filled by the port's recv and handed back to its send. Two
 *  addresses are the same controller's when len and bytes[0..len) are equal (the host
 *  build: IPv4 address and port, 6 bytes). `port` is the source port as named in control
 *  reports (0 where the transport has none); it is not part of the comparison. */
#define RELAY_ADDR_MAX 18
typedef struct {
    uint8_t len;                  /**< 0: no address */
    uint8_t bytes[RELAY_ADDR_MAX];
    uint16_t port;
} relay_addr_t;

/** Send one datagram to `to`; returns bytes sent or < 0 (must not block). */
typedef int (*relay_send_fn)(void *ctx, const relay_addr_t *to, const uint8_t *buf, size_t len);
/** Receive one datagram into buf and its source address into *from; returns its length, 0
 *  when none is waiting (must not block), < 0 on error. */
typedef int (*relay_recv_fn)(void *ctx, relay_addr_t *from, uint8_t *buf, size_t cap);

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
    void *io_ctx;
} relay_config_t;

typedef enum { RELAY_DISARMED = 0, RELAY_ARMED = 1, RELAY_CUT = 2 } relay_mode_t;

/* Why the motors were cut (bits of relay_t.cut_reason; HEARTBEAT custom_mode bits 8..15). */
#define RELAY_CUT_LINK_TIMEOUT 0x01u
#define RELAY_CUT_NOT_LEVEL 0x02u
#define RELAY_CUT_MAX_FLIGHT_TIME 0x04u
#define RELAY_CUT_HORIZ_ACC 0x08u
#define RELAY_CUT_KILL 0x10u /**< the kill command, from any key holder */

/* Status bits as reported: SERVO_OUTPUT_RAW.port = mode (bits 0-1) | (cut_reason & 0x0F)
 * << 2 (bits 2-5) | RELAY_STATUS_LOCKED (bit 6) | RELAY_CUT_KILL as bit 7;
 * HEARTBEAT.custom_mode = mode (bits 0-1) | RELAY_STATUS_LOCKED (bit 6) | cut_reason << 8
 * (bits 8-15, the full reason byte). */
#define RELAY_STATUS_LOCKED 0x40u /**< no session yet: commands dropped, motors off */
#define RELAY_STATUS_KILL 0x80u   /**< SERVO_OUTPUT_RAW.port bit 7: cut by the kill */

typedef struct {
    uint32_t rx_datagrams, rx_packets, parse_errors;
    uint32_t unsigned_dropped, bad_signature, replayed;
    uint32_t cmd_accepted, cmd_invalid, cmd_stale;
    uint32_t tx_datagrams, tx_errors, timesync_replies;
    uint32_t cmd_locked;          /**< authentic commands dropped: no session yet */
    uint32_t cmd_outside_session; /**< authentic commands of the owner with a signature
                                       timestamp <= T0 (defensive: the owner's stream check
                                       already implies > T0) */
    uint32_t cmd_not_owner;       /**< valid commands from anyone but the owner (dropped,
                                       answered with a control report) */
    uint32_t control_reports;     /**< control reports sent (rate-limited) */
    uint32_t reports_suppressed;  /**< control reports not sent: within RELAY_REPORT_TICKS */
    uint32_t kills;               /**< kill commands obeyed (each answered ACCEPTED) */
    uint32_t kill_refused;        /**< signed: authentic kills not newer than the boot's
                                       newest session T0 (recorded before it: ignored) */
    uint32_t owner_claims;        /**< owners taken (session opened / first command) */
    uint32_t owner_releases;      /**< owners released (disarmed or cut, silent 2 s; or by
                                       their own release command) */
    uint32_t owner_released_by_owner; /**< ... of which by the owner's release command */
    uint32_t streams_evicted;     /**< stream slots reused (LRU, never the owner's) */
    uint32_t stream_too_old;      /**< new streams refused: at or below the evicted floor, or
                                       older than the newest authentic timestamp - 60 s
                                       (also counted in `replayed`) */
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
    uint64_t rx_sign_ts[RELAY_STREAMS];     /**< newest authentic signing timestamp per stream */
    uint8_t rx_sign_key[RELAY_STREAMS][3];  /**< stream = (sysid, compid, link id) */
    uint32_t rx_sign_tick[RELAY_STREAMS];   /**< tick of its newest authentic packet (LRU) */
    uint8_t n_streams;
    uint64_t rx_newest_ts;        /**< newest authentic signing timestamp of any stream */
    uint64_t evicted_floor;       /**< newest timestamp of any evicted stream: a new stream
                                       must be above it */
    uint64_t tx_sign_ts;
    uint32_t flow_ticks;          /**< ticks integrated into flow_int since the last sample */
    float flow_int[2], gyro_int[3];
    int16_t motors[4];            /**< the last motors_speed written */
    uint8_t horiz_acc_count;      /**< consecutive ticks above max_horiz_acc_mps2 */
    uint8_t reported_status;      /**< the SERVO_OUTPUT_RAW.port last sent */
    uint32_t reported_custom;     /**< the HEARTBEAT.custom_mode last sent (a change: at once) */
    bool locked;                  /**< signed mode, no session yet */
    uint64_t nonce;               /**< N of this boot (0: none, stays locked) */
    uint64_t session_ts;          /**< T0: signature timestamp of the unlocking response */
    uint8_t session_key[3];       /**< the session's stream (sysid, compid, link id) */
    uint32_t session_tick;        /**< tick at which the session was established */
    uint64_t kill_floor;          /**< signed: the newest T0 of this boot; a kill must be
                                       newer (a kill recorded before the session opened, in an
                                       earlier boot, never acts) */
    uint32_t releases;            /**< owner releases so far (the re-lock nonce counter) */
    bool cmd_since_cut;           /**< an owner command was accepted after the last cut (a
                                       cut clears only on a disarmed command after it) */
    /* control authority */
    bool have_owner;
    relay_addr_t owner_addr;      /**< the owner's source address */
    uint8_t owner_key[3];         /**< the owner's (sysid, compid, link id; 0 unsigned) */
    uint32_t owner_tick;          /**< tick of the owner's newest authentic packet */
    relay_addr_t last_src;        /**< address of the last authentic packet (while free, the
                                       sensor stream and the challenges go here) */
    bool have_last_src;
    bool have_report;             /**< a control report was sent (report_tick valid) */
    uint32_t report_tick;         /**< tick of the last control report */
    relay_stats_t stats;
} relay_t;

/** Defaults of docs/drone.md (50 ms, 20 s, 10 deg, 6 m/s^2, 0..500); signing on, key zero, boot
 *  nonce 0 (the port must set it, or the relay stays locked). */
void relay_default_config(relay_config_t *cfg);
/** Start (a boot) the relay: disarmed, motors off, no owner; signed: locked, nonce from
 *  cfg.boot_nonce, every stream forgotten. */
void relay_init(relay_t *r, const relay_config_t *cfg);
/** One 5 ms tick: receive, decide, write motors_speed, send sensors. */
void relay_step(relay_t *r, const HAL_acquisition_t *acq, HAL_command_t *cmd);
/** The motor command 0..500 for a normalised control omega^2/omega_max^2. */
int16_t relay_motor_cmd(const relay_config_t *cfg, float control);
/** SERVO_OUTPUT_RAW.port as reported now (mode, cut reasons, RELAY_STATUS_LOCKED). */
uint8_t relay_status_port(const relay_t *r);
/** The nonce of the k-th re-lock (k >= 1) of a boot with boot nonce `boot`: the first 8
 *  bytes of SHA-256(boot as 8 bytes big-endian || k as 4 bytes big-endian), big-endian,
 *  & RELAY_NONCE_MASK (no new entropy needed; the caller skips 0 and repeats). */
uint64_t relay_derive_nonce(uint64_t boot, uint32_t k);
/** Verify a received MAVLink 2 signature (verify first, constant time); 1 ok, 0 bad. */
int relay_signature_ok(const uint8_t key[32], const uint8_t *frame, size_t len);
/** The relay used by RSEDU_control (set up with relay_init before the firmware starts). */
extern relay_t g_relay;

#endif
