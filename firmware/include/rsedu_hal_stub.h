/*
 * Stub of the educational firmware's control hook, declared from its public description
 * (docs/drone.md): every 5 ms the firmware calls RSEDU_control(HAL_acquisition_t*, HAL_command_t*)
 * with the newest sensor data and reads int16 motors_speed[4] (0..500, omega^2 =
 * 13840.8 * cmd) back. The field names below are OURS; nothing is copied from the
 * firmware. On the drone, relay_port.h maps the firmware's real structures onto these
 * (docs/lab-guide.md, "Building and loading the relay").
 *
 * Per-boot entropy (signed mode, docs/relay-session.md): before relay_init, the port sets
 * relay_config_t.boot_nonce to a value that is fresh and unpredictable on EVERY boot. The
 * drone has no RTC, no persistent storage the relay may use, and no hardware RNG we rely
 * on, so relay_port.c gathers it: the least significant bits of many raw IMU, pressure and
 * ADC (battery) readings taken at start-up (sensor noise) mixed with a free-running
 * timer/cycle counter read between them, hashed (e.g. mavlink_sha256 over the samples) into
 * 64 bits. Never a constant, a build-time value, the MAC address or anything saved from
 * an earlier boot: a nonce that repeats lets a recorded session fly again. A port that
 * cannot gather entropy leaves it 0: the relay then stays locked (it refuses to fly).
 */
#ifndef RSEDU_HAL_STUB_H
#define RSEDU_HAL_STUB_H

#include <stdint.h>

/** What the hook sees each 5 ms tick (SI units, body frame FRD). */
typedef struct {
    float accel_mps2[3];      /**< specific force (incl. gravity): level at rest (0, 0, -9.81) */
    float gyro_radps[3];      /**< body rates p, q, r */
    uint8_t imu_samples;      /**< FIFO samples averaged into the two above (1..5; 0 = none) */
    float pressure_alt_m;     /**< barometric altitude, up positive (MS5607) */
    float sonar_m;            /**< ultrasound slant range */
    uint8_t sonar_new;        /**< 1 when sonar_m is a new reading */
    float flow_radps[2];      /**< optical flow angular rate about body x, y (not derotated) */
    uint8_t flow_quality;     /**< 0..255 */
    uint8_t flow_new;         /**< 1 when the flow is a new (60 Hz) sample */
    float battery_v;          /**< battery voltage */
} HAL_acquisition_t;

/** What the hook writes back. */
typedef struct {
    int16_t motors_speed[4];  /**< 0..500 per rotor (rotor order: docs/model.md §1) */
} HAL_command_t;

/** The hook, called by the firmware every 5 ms. */
void RSEDU_control(HAL_acquisition_t *acq, HAL_command_t *cmd);

#endif
