/* Unit tests of the onboard relay against a fake transport (run by `make test`). */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "common/mavlink.h"

#include "relay.h"

static int g_fail = 0, g_checks = 0;
#define CHECK(cond) do { g_checks++; if (!(cond)) { g_fail++; \
    fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); } } while (0)

/* ---------------------------------------------------------------- fake transport */
#define QN 64
typedef struct { uint8_t buf[QN][RELAY_MAX_DATAGRAM]; int len[QN]; int head, tail; } queue_t;
static queue_t inq, outq;
static void q_push(queue_t *q, const uint8_t *b, int n) {
    memcpy(q->buf[q->tail % QN], b, (size_t)n); q->len[q->tail % QN] = n; q->tail++; }
static int q_pop(queue_t *q, uint8_t *b, size_t cap) {
    if (q->head == q->tail) return 0;
    int n = q->len[q->head % QN]; if ((size_t)n > cap) n = (int)cap;
    memcpy(b, q->buf[q->head % QN], (size_t)n); q->head++; return n; }
static int fake_send(void *ctx, const uint8_t *b, size_t n) { (void)ctx; q_push(&outq, b, (int)n); return (int)n; }
static int fake_recv(void *ctx, uint8_t *b, size_t cap) { (void)ctx; return q_pop(&inq, b, cap); }

/* ---------------------------------------------------------------- the service side */
#define CH_GCS MAVLINK_COMM_2
static const uint8_t KEY[32] = {1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16,
                                17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32};
static mavlink_signing_t gcs_sign;
static uint64_t gcs_ts = 700000000000ull; /* about 2017 in 10 us units */

static int gcs_cmd(uint8_t *out, const float c4[4], int armed, uint64_t t_us, const uint8_t *key,
                   int sign, uint64_t ts)
{
    mavlink_status_t *st = mavlink_get_channel_status(CH_GCS);
    memset(&gcs_sign, 0, sizeof(gcs_sign));
    memcpy(gcs_sign.secret_key, key, 32);
    gcs_sign.flags = MAVLINK_SIGNING_FLAG_SIGN_OUTGOING;
    gcs_sign.timestamp = ts;
    st->signing = sign ? &gcs_sign : NULL;
    float controls[16] = {0};
    memcpy(controls, c4, 4 * sizeof(float));
    mavlink_message_t m;
    mavlink_msg_hil_actuator_controls_pack_chan(255, 190, CH_GCS, &m, t_us, controls,
                                                armed ? MAV_MODE_FLAG_SAFETY_ARMED : 0, 0);
    st->signing = NULL;
    return mavlink_msg_to_send_buffer(out, &m);
}
static void send_cmd(const float c4[4], int armed, uint64_t t_us) {
    uint8_t b[300]; int n = gcs_cmd(b, c4, armed, t_us, KEY, 1, ++gcs_ts); q_push(&inq, b, n); }

static HAL_acquisition_t level(void) {
    HAL_acquisition_t a; memset(&a, 0, sizeof(a));
    a.accel_mps2[2] = -9.81f; a.imu_samples = 1; a.pressure_alt_m = 0.0f; a.battery_v = 3.9f;
    return a; }

static relay_t R;
static void setup(uint32_t max_flight_ticks) {
    relay_config_t cfg; relay_default_config(&cfg);
    memcpy(cfg.key, KEY, 32); cfg.send = fake_send; cfg.recv = fake_recv;
    if (max_flight_ticks) cfg.max_flight_ticks = max_flight_ticks;
    relay_init(&R, &cfg);
    memset(&inq, 0, sizeof(inq)); memset(&outq, 0, sizeof(outq));
}
static HAL_command_t tick(const HAL_acquisition_t *a) {
    HAL_command_t c; memset(&c, 0x7f, sizeof(c)); relay_step(&R, a, &c); outq.head = outq.tail; return c; }

static const float HALF[4] = {0.5f, 0.25f, 1.0f, 0.0f};

/* ---------------------------------------------------------------- tests */
static void test_motor_mapping(void) {
    relay_config_t cfg; relay_default_config(&cfg);
    CHECK(relay_motor_cmd(&cfg, 0.0f) == 0);
    CHECK(relay_motor_cmd(&cfg, 1.0f) == 500);
    CHECK(relay_motor_cmd(&cfg, 0.5f) == 250);
    CHECK(relay_motor_cmd(&cfg, 2.0f) == 500);     /* clamped */
    CHECK(relay_motor_cmd(&cfg, -1.0f) == 0);
    CHECK(relay_motor_cmd(&cfg, NAN) == 0);
    /* hover: omega^2 = 3.4917e6 -> cmd = omega^2 / 13840.8 = 252.3 */
    CHECK(relay_motor_cmd(&cfg, 3.4917e6f / cfg.omega_sq_max) == 252);
}

static void test_sha256_vector(void) {
    /* sha256("abc") = ba7816bf 8f01cfea ... : the first 48 bits */
    mavlink_sha256_ctx ctx; uint8_t out[6];
    mavlink_sha256_init(&ctx); mavlink_sha256_update(&ctx, (const uint8_t *)"abc", 3);
    mavlink_sha256_final_48(&ctx, out);
    const uint8_t want[6] = {0xba, 0x78, 0x16, 0xbf, 0x8f, 0x01};
    CHECK(memcmp(out, want, 6) == 0);
}

static void test_arm_and_command(void) {
    setup(0);
    HAL_acquisition_t a = level();
    HAL_command_t c = tick(&a);
    CHECK(c.motors_speed[0] == 0 && R.mode == RELAY_DISARMED);
    send_cmd(HALF, 1, 0);
    c = tick(&a);
    CHECK(R.mode == RELAY_ARMED);
    CHECK(c.motors_speed[0] == 250 && c.motors_speed[1] == 125 && c.motors_speed[2] == 500 &&
          c.motors_speed[3] == 0);
    CHECK(R.stats.cmd_accepted == 1);
    /* the command is held between commands (within 50 ms) */
    for (int i = 0; i < 5; i++) c = tick(&a);
    CHECK(c.motors_speed[0] == 250 && R.mode == RELAY_ARMED);
    /* a disarm command stops the motors */
    send_cmd(HALF, 0, 5000);
    c = tick(&a);
    CHECK(R.mode == RELAY_DISARMED && c.motors_speed[0] == 0);
}

static void test_unsigned_and_forged_dropped(void) {
    setup(0);
    HAL_acquisition_t a = level();
    uint8_t b[300]; int n;
    n = gcs_cmd(b, HALF, 1, 0, KEY, 0, 0);                      /* unsigned */
    q_push(&inq, b, n);
    uint8_t wrong[32]; memcpy(wrong, KEY, 32); wrong[0] ^= 0xff;
    n = gcs_cmd(b, HALF, 1, 0, wrong, 1, 0xFFFFFFFFFFFFull - 5);  /* forged, far future */
    q_push(&inq, b, n);
    HAL_command_t c = tick(&a);
    CHECK(R.stats.unsigned_dropped == 1 && R.stats.bad_signature == 1);
    CHECK(R.mode == RELAY_DISARMED && c.motors_speed[0] == 0);
    /* the forged future timestamp did not lock the real service out */
    send_cmd(HALF, 1, 0);
    c = tick(&a);
    CHECK(R.mode == RELAY_ARMED && c.motors_speed[0] == 250);
    /* replay of an authentic packet is dropped */
    n = gcs_cmd(b, HALF, 1, 5000, KEY, 1, gcs_ts);            /* same timestamp again */
    q_push(&inq, b, n);
    tick(&a);
    CHECK(R.stats.replayed == 1);
    /* a flipped payload byte: CRC or signature failure, never accepted */
    n = gcs_cmd(b, HALF, 1, 10000, KEY, 1, ++gcs_ts);
    b[12] ^= 0x01;
    q_push(&inq, b, n);
    uint32_t acc = R.stats.cmd_accepted;
    tick(&a);
    CHECK(R.stats.cmd_accepted == acc);
}

static void test_invalid_and_stale_commands(void) {
    setup(0);
    HAL_acquisition_t a = level();
    send_cmd(HALF, 1, 10000);
    tick(&a);
    const float bad1[4] = {NAN, 0, 0, 0}, bad2[4] = {1.5f, 0, 0, 0}, bad3[4] = {-0.1f, 0, 0, 0};
    send_cmd(bad1, 1, 15000); send_cmd(bad2, 1, 15000); send_cmd(bad3, 1, 15000);
    const float other[4] = {0.1f, 0.1f, 0.1f, 0.1f};
    send_cmd(other, 1, 5000); /* older than the newest: stale */
    HAL_command_t c = tick(&a);
    CHECK(R.stats.cmd_invalid == 3 && R.stats.cmd_stale == 1);
    CHECK(c.motors_speed[0] == 250);
}

static void test_link_timeout_latches(void) {
    setup(0);
    HAL_acquisition_t a = level();
    send_cmd(HALF, 1, 0);
    HAL_command_t c = tick(&a);
    CHECK(R.mode == RELAY_ARMED);
    for (int i = 0; i < 10; i++) c = tick(&a);        /* 50 ms after the command: still on */
    CHECK(R.mode == RELAY_ARMED && c.motors_speed[0] == 250);
    c = tick(&a);                                     /* 55 ms: cut */
    CHECK(R.mode == RELAY_CUT && (R.cut_reason & RELAY_CUT_LINK_TIMEOUT) && c.motors_speed[0] == 0);
    send_cmd(HALF, 1, 60000);                          /* armed commands again: stays cut */
    c = tick(&a);
    CHECK(R.mode == RELAY_CUT && c.motors_speed[0] == 0);
    send_cmd(HALF, 0, 65000);                          /* disarm clears the latch */
    tick(&a);
    CHECK(R.mode == RELAY_DISARMED && R.cut_reason == 0);
    send_cmd(HALF, 1, 70000);
    c = tick(&a);
    CHECK(R.mode == RELAY_ARMED && c.motors_speed[0] == 250);
}

static void test_not_level_refuses_arming(void) {
    setup(0);
    HAL_acquisition_t a = level();
    float t = 0.35f; /* 20 deg roll */
    a.accel_mps2[1] = 9.81f * sinf(t); a.accel_mps2[2] = -9.81f * cosf(t);
    send_cmd(HALF, 1, 0);
    HAL_command_t c = tick(&a);
    CHECK(R.mode == RELAY_CUT && (R.cut_reason & RELAY_CUT_NOT_LEVEL) && c.motors_speed[0] == 0);
    /* 5 deg is level enough */
    setup(0);
    a = level(); t = 0.087f;
    a.accel_mps2[0] = 9.81f * sinf(t); a.accel_mps2[2] = -9.81f * cosf(t);
    send_cmd(HALF, 1, 0);
    tick(&a);
    CHECK(R.mode == RELAY_ARMED);
}

static void test_max_flight_time_and_horizontal_acc(void) {
    setup(100);
    HAL_acquisition_t a = level();
    HAL_command_t c;
    for (int i = 0; i <= 100; i++) { send_cmd(HALF, 1, (uint64_t)i * 5000); c = tick(&a); }
    CHECK(R.mode == RELAY_ARMED && c.motors_speed[0] == 250);
    send_cmd(HALF, 1, 101 * 5000); c = tick(&a);
    CHECK(R.mode == RELAY_CUT && (R.cut_reason & RELAY_CUT_MAX_FLIGHT_TIME) && c.motors_speed[0] == 0);
    setup(0);
    send_cmd(HALF, 1, 0); tick(&a);
    CHECK(R.mode == RELAY_ARMED);
    a.accel_mps2[0] = 30.0f;                 /* one-sample impact spike: no cut */
    send_cmd(HALF, 1, 5000); c = tick(&a);
    a.accel_mps2[0] = 0.0f;
    send_cmd(HALF, 1, 10000); c = tick(&a);
    CHECK(R.mode == RELAY_ARMED && c.motors_speed[0] == 250);
    a.accel_mps2[0] = 7.0f;                  /* persistent: cut on the 4th tick */
    for (int i = 0; i < 3; i++) { send_cmd(HALF, 1, 15000 + 5000 * (uint64_t)i); c = tick(&a); }
    CHECK(R.mode == RELAY_ARMED);
    send_cmd(HALF, 1, 30000); c = tick(&a);
    CHECK(R.mode == RELAY_CUT && (R.cut_reason & RELAY_CUT_HORIZ_ACC) && c.motors_speed[0] == 0);
}

/* parse every message of the newest outbound datagram */
static int parse_out(mavlink_message_t *msgs, int cap, int *n_signed_ok) {
    int n = 0; *n_signed_ok = 0;
    if (outq.tail == 0) return 0;
    const uint8_t *b = outq.buf[(outq.tail - 1) % QN]; int len = outq.len[(outq.tail - 1) % QN];
    mavlink_status_t st; mavlink_message_t m;
    mavlink_get_channel_status(MAVLINK_COMM_3)->signing = NULL;
    for (int i = 0; i < len && n < cap; i++)
        if (mavlink_parse_char(MAVLINK_COMM_3, b[i], &m, &st) == MAVLINK_FRAMING_OK) {
            uint8_t fb[MAVLINK_MAX_PACKET_LEN]; uint16_t fl = mavlink_msg_to_send_buffer(fb, &m);
            *n_signed_ok += relay_signature_ok(KEY, fb, fl);
            msgs[n++] = m;
        }
    return n;
}

static void test_sensor_packets(void) {
    setup(0);
    HAL_acquisition_t a = level();
    a.gyro_radps[0] = 0.1f; a.pressure_alt_m = 1.25f;
    a.flow_radps[0] = 0.2f; a.flow_radps[1] = -0.4f; a.flow_quality = 200;
    a.sonar_m = 1.234f; a.sonar_new = 1;
    HAL_command_t c; mavlink_message_t ms[8]; int ok = 0;
    relay_step(&R, &a, &c);                                  /* tick 0: heartbeat too */
    int n = parse_out(ms, 8, &ok);
    CHECK(n == 5 && ok == 5);                     /* HB, SYS_STATUS, SERVO_OUTPUT, IMU, sonar */
    CHECK(ms[2].msgid == MAVLINK_MSG_ID_SERVO_OUTPUT_RAW);
    CHECK(mavlink_msg_servo_output_raw_get_servo1_raw(&ms[2]) == 0);
    for (int i = 2; i < 4; i++) ms[i] = ms[i + 1];
    CHECK(ms[0].msgid == MAVLINK_MSG_ID_HEARTBEAT && ms[1].msgid == MAVLINK_MSG_ID_SYS_STATUS);
    CHECK(mavlink_msg_sys_status_get_voltage_battery(&ms[1]) == 3900);
    CHECK(ms[2].msgid == MAVLINK_MSG_ID_HIGHRES_IMU);
    CHECK(fabsf(mavlink_msg_highres_imu_get_zacc(&ms[2]) + 9.81f) < 1e-6f);
    CHECK(fabsf(mavlink_msg_highres_imu_get_xgyro(&ms[2]) - 0.1f) < 1e-6f);
    CHECK(fabsf(mavlink_msg_highres_imu_get_pressure_alt(&ms[2]) - 1.25f) < 1e-6f);
    CHECK(ms[3].msgid == MAVLINK_MSG_ID_DISTANCE_SENSOR);
    CHECK(mavlink_msg_distance_sensor_get_current_distance(&ms[3]) == 123);
    CHECK(mavlink_msg_distance_sensor_get_signal_quality(&ms[3]) == 100);
    a.sonar_new = 0;
    relay_step(&R, &a, &c); relay_step(&R, &a, &c);
    a.flow_new = 1;
    relay_step(&R, &a, &c);                                   /* tick 3: flow, 3 ticks integrated */
    n = parse_out(ms, 8, &ok);
    CHECK(n == 2 && ok == 2);
    CHECK(ms[0].msgid == MAVLINK_MSG_ID_HIGHRES_IMU && mavlink_msg_highres_imu_get_time_usec(&ms[0]) == 15000);
    CHECK(ms[1].msgid == MAVLINK_MSG_ID_OPTICAL_FLOW_RAD);
    CHECK(mavlink_msg_optical_flow_rad_get_integration_time_us(&ms[1]) == 20000);
    /* 4 ticks of 0.2 rad/s x 5 ms since start (the first flow sample integrates from tick 0) */
    CHECK(fabsf(mavlink_msg_optical_flow_rad_get_integrated_x(&ms[1]) - 4 * 0.2f * 0.005f) < 1e-6f);
    CHECK(fabsf(mavlink_msg_optical_flow_rad_get_integrated_xgyro(&ms[1]) - 4 * 0.1f * 0.005f) < 1e-6f);
    CHECK(mavlink_msg_optical_flow_rad_get_quality(&ms[1]) == 200);
}

static void test_timesync_answered(void) {
    setup(0);
    HAL_acquisition_t a = level();
    mavlink_status_t *st = mavlink_get_channel_status(CH_GCS);
    memset(&gcs_sign, 0, sizeof(gcs_sign)); memcpy(gcs_sign.secret_key, KEY, 32);
    gcs_sign.flags = MAVLINK_SIGNING_FLAG_SIGN_OUTGOING; gcs_sign.timestamp = ++gcs_ts;
    st->signing = &gcs_sign;
    mavlink_message_t m; uint8_t b[300];
    mavlink_msg_timesync_pack_chan(255, 190, CH_GCS, &m, 0, 123456789);
    st->signing = NULL;
    q_push(&inq, b, mavlink_msg_to_send_buffer(b, &m));
    tick(&a);
    CHECK(R.stats.timesync_replies == 1);
    q_push(&inq, b, mavlink_msg_to_send_buffer(b, &m));          /* a replay: dropped */
    tick(&a);
    CHECK(R.stats.replayed == 1 && R.stats.timesync_replies == 1);
}

int main(void) {
    test_motor_mapping();
    test_sha256_vector();
    test_arm_and_command();
    test_unsigned_and_forged_dropped();
    test_invalid_and_stale_commands();
    test_link_timeout_latches();
    test_not_level_refuses_arming();
    test_max_flight_time_and_horizontal_acc();
    test_sensor_packets();
    test_timesync_answered();
    printf("relay unit tests: %d checks, %d failed\n", g_checks, g_fail);
    return g_fail ? 1 : 0;
}
