/*
 * spider-hil onboard relay (C99): sensors out as MAVLink 2, motor commands in, and the
 * onboard safety cuts. Platform independent: the transport is two callbacks (non-blocking
 * datagram send/receive), so the same code runs on the drone (UDP over Bluetooth PAN), in
 * the host build (POSIX UDP) and in the unit tests (a fake transport).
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

typedef struct {
    uint32_t rx_datagrams, rx_packets, parse_errors;
    uint32_t unsigned_dropped, bad_signature, replayed;
    uint32_t cmd_accepted, cmd_invalid, cmd_stale;
    uint32_t tx_datagrams, tx_errors, timesync_replies;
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
    relay_mode_t reported_mode;
    relay_stats_t stats;
} relay_t;

/** Defaults of SPEC §9 (50 ms, 20 s, 10 deg, 6 m/s^2, 0..500); signing on, key zero. */
void relay_default_config(relay_config_t *cfg);
/** Start (or restart) the relay: disarmed, motors off. */
void relay_init(relay_t *r, const relay_config_t *cfg);
/** One 5 ms tick: receive, decide, write motors_speed, send sensors. */
void relay_step(relay_t *r, const HAL_acquisition_t *acq, HAL_command_t *cmd);
/** The motor command 0..500 for a normalised control omega^2/omega_max^2. */
int16_t relay_motor_cmd(const relay_config_t *cfg, float control);
/** Verify a received MAVLink 2 signature (verify first, constant time); 1 ok, 0 bad. */
int relay_signature_ok(const uint8_t key[32], const uint8_t *frame, size_t len);
/** The relay used by RSEDU_control (set up with relay_init before the firmware starts). */
extern relay_t g_relay;

#endif
