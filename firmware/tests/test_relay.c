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
/* Datagrams carry addresses: the service-side clients send from ADDR[g_from] (A by
 * default); what the relay sends is queued with its destination. */
enum { A = 0, B = 1, C = 2, N_ADDR = 3 };
static const relay_addr_t ADDR[N_ADDR] = {
    {6, {127, 0, 0, 1, 0x9c, 0x40}, 40000},  /* A: 127.0.0.1:40000 */
    {6, {127, 0, 0, 1, 0x9c, 0x41}, 40001},  /* B: 127.0.0.1:40001 */
    {6, {127, 0, 0, 2, 0x9c, 0x40}, 40000},  /* C: 127.0.0.2:40000 (A's port, another host) */
};
static int g_from = A;
#define QN 64
typedef struct { uint8_t buf[QN][RELAY_MAX_DATAGRAM]; int len[QN]; relay_addr_t addr[QN];
                 int head, tail; } queue_t;
static queue_t inq, outq;
static void q_push_addr(queue_t *q, const relay_addr_t *a, const uint8_t *b, int n) {
    memcpy(q->buf[q->tail % QN], b, (size_t)n); q->len[q->tail % QN] = n;
    q->addr[q->tail % QN] = *a; q->tail++; }
static void q_push(queue_t *q, const uint8_t *b, int n) { q_push_addr(q, &ADDR[g_from], b, n); }
static int q_pop(queue_t *q, relay_addr_t *a, uint8_t *b, size_t cap) {
    if (q->head == q->tail) return 0;
    int n = q->len[q->head % QN]; if ((size_t)n > cap) n = (int)cap;
    memcpy(b, q->buf[q->head % QN], (size_t)n); *a = q->addr[q->head % QN]; q->head++; return n; }
static int fake_send(void *ctx, const relay_addr_t *to, const uint8_t *b, size_t n) {
    (void)ctx; q_push_addr(&outq, to, b, (int)n); return (int)n; }
static int fake_recv(void *ctx, relay_addr_t *from, uint8_t *b, size_t cap) {
    (void)ctx; return q_pop(&inq, from, b, cap); }
static int addr_is(const relay_addr_t *a, int who) {
    return a->len == ADDR[who].len && memcmp(a->bytes, ADDR[who].bytes, a->len) == 0; }

/* ---------------------------------------------------------------- the service side */
#define CH_GCS MAVLINK_COMM_2
static const uint8_t KEY[32] = {1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16,
                                17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32};
static mavlink_signing_t gcs_sign;
static uint64_t gcs_ts = 700000000000ull; /* about 2017 in 10 us units */

/* Sign what is packed next on CH_GCS with `key` at timestamp `ts` (sign = 0: unsigned). */
static void gcs_signing(const uint8_t *key, int sign, uint64_t ts, uint8_t link_id) {
    mavlink_status_t *st = mavlink_get_channel_status(CH_GCS);
    memset(&gcs_sign, 0, sizeof(gcs_sign));
    memcpy(gcs_sign.secret_key, key, 32);
    gcs_sign.flags = MAVLINK_SIGNING_FLAG_SIGN_OUTGOING;
    gcs_sign.timestamp = ts;
    gcs_sign.link_id = link_id;
    st->signing = sign ? &gcs_sign : NULL;
}
static int gcs_finish(uint8_t *out, mavlink_message_t *m) {
    mavlink_get_channel_status(CH_GCS)->signing = NULL;
    return mavlink_msg_to_send_buffer(out, m);
}

static int gcs_cmd_from(uint8_t *out, const float c4[4], int armed, uint64_t t_us,
                        const uint8_t *key, int sign, uint64_t ts, uint8_t sysid, uint8_t link)
{
    gcs_signing(key, sign, ts, link);
    float controls[16] = {0};
    memcpy(controls, c4, 4 * sizeof(float));
    mavlink_message_t m;
    mavlink_msg_hil_actuator_controls_pack_chan(sysid, 190, CH_GCS, &m, t_us, controls,
                                                armed ? MAV_MODE_FLAG_SAFETY_ARMED : 0, 0);
    return gcs_finish(out, &m);
}
static int gcs_cmd(uint8_t *out, const float c4[4], int armed, uint64_t t_us, const uint8_t *key,
                   int sign, uint64_t ts) {
    return gcs_cmd_from(out, c4, armed, t_us, key, sign, ts, 255, 0); }
static void send_cmd(const float c4[4], int armed, uint64_t t_us) {
    uint8_t b[300]; int n = gcs_cmd(b, c4, armed, t_us, KEY, 1, ++gcs_ts); q_push(&inq, b, n); }

/* A TIMESYNC (tc1, ts1) from the service: tc1 = 0 a request, tc1 != 0 a response. */
static int gcs_timesync(uint8_t *out, int64_t tc1, int64_t ts1, const uint8_t *key, int sign,
                        uint64_t ts) {
    gcs_signing(key, sign, ts, 0);
    mavlink_message_t m;
    mavlink_msg_timesync_pack_chan(255, 190, CH_GCS, &m, tc1, ts1);
    return gcs_finish(out, &m);
}
static void send_timesync(int64_t tc1, int64_t ts1) {
    uint8_t b[300]; q_push(&inq, b, gcs_timesync(b, tc1, ts1, KEY, 1, ++gcs_ts)); }

static HAL_acquisition_t level(void) {
    HAL_acquisition_t a; memset(&a, 0, sizeof(a));
    a.accel_mps2[2] = -9.81f; a.imu_samples = 1; a.pressure_alt_m = 0.0f; a.battery_v = 3.9f;
    return a; }

static relay_t R;
static const uint64_t NONCE_A = 0x0123456789abcdefull, NONCE_B = 0x5eedf00dcafe1234ull;
/* A boot: nonce as the HAL gave it (signed mode: locked until the challenge is answered). */
static void boot(uint32_t max_flight_ticks, uint64_t nonce, bool signing) {
    relay_config_t cfg; relay_default_config(&cfg);
    memcpy(cfg.key, KEY, 32); cfg.send = fake_send; cfg.recv = fake_recv;
    if (max_flight_ticks) cfg.max_flight_ticks = max_flight_ticks;
    cfg.boot_nonce = nonce; cfg.signing = signing;
    relay_init(&R, &cfg);
    memset(&inq, 0, sizeof(inq)); memset(&outq, 0, sizeof(outq));
    g_from = A;
}
static HAL_command_t tick(const HAL_acquisition_t *a) {
    HAL_command_t c; memset(&c, 0x7f, sizeof(c)); relay_step(&R, a, &c); outq.head = outq.tail; return c; }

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
    mavlink_reset_channel_status(MAVLINK_COMM_3);
    return n;
}

/* The challenge (TIMESYNC request) in the newest outbound datagram: 1 and its ts1, or 0.
 * (Decoded into a local struct: the generated decoder copies with memcpy, so no int64 is
 * read from an element of the packed mavlink_message_t array, which traps on 32-bit ARM.) */
static int challenge_in_out(int64_t *ts1, int *signed_ok) {
    mavlink_message_t ms[8]; int ok = 0;
    int n = parse_out(ms, 8, &ok);
    *signed_ok = ok == n && n > 0;
    for (int i = 0; i < n; i++) {
        if (ms[i].msgid != MAVLINK_MSG_ID_TIMESYNC) continue;
        mavlink_timesync_t t; mavlink_msg_timesync_decode(&ms[i], &t);
        if (t.tc1 == 0) { *ts1 = t.ts1; return 1; }
    }
    return 0;
}

/* A HEARTBEAT from the service (A, its session stream): the relay learns where to send. */
static void send_hello(void) {
    gcs_signing(KEY, 1, ++gcs_ts, 0);
    mavlink_message_t m;
    mavlink_msg_heartbeat_pack_chan(255, 190, CH_GCS, &m, MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID,
                                    0, 0, MAV_STATE_ACTIVE);
    uint8_t b[300]; q_push(&inq, b, gcs_finish(b, &m));
}

/* The service's half of the handshake: run to the next challenge, answer it (queued for
 * the next tick). Returns the nonce it echoed (0: no challenge came). */
static int64_t answer_challenge(const HAL_acquisition_t *a) {
    HAL_command_t c;
    if (!R.have_last_src) send_hello(); /* nothing heard yet: the relay sends nowhere */
    while (R.tick % RELAY_CHALLENGE_TICKS != 0) tick(a);
    relay_step(&R, a, &c);
    int64_t n = 0; int ok = 0;
    int got = challenge_in_out(&n, &ok);
    outq.head = outq.tail;
    if (!got || !ok) return 0;
    send_timesync(424242, n);
    return n;
}
static HAL_acquisition_t level(void);
/* Boot (signed, NONCE_A) and establish the session, as the service does. */
static void setup(uint32_t max_flight_ticks) {
    boot(max_flight_ticks, NONCE_A, true);
    HAL_acquisition_t a = level();
    answer_challenge(&a);
    tick(&a); /* the response is read here: unlocked */
    CHECK(!R.locked);
}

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

static void test_sensor_packets(void) {
    boot(0, NONCE_A, true);                                  /* locked: no session yet */
    HAL_acquisition_t a = level();
    a.gyro_radps[0] = 0.1f; a.pressure_alt_m = 1.25f;
    a.flow_radps[0] = 0.2f; a.flow_radps[1] = -0.4f; a.flow_quality = 200;
    a.sonar_m = 1.234f; a.sonar_new = 1;
    HAL_command_t c; mavlink_message_t ms[8]; int ok = 0;
    send_hello();                                            /* where to send (free: A) */
    relay_step(&R, &a, &c);                                  /* tick 0: heartbeat too */
    int n = parse_out(ms, 8, &ok);
    CHECK(n == 6 && ok == 6);        /* HB, SYS_STATUS, SERVO_OUTPUT, IMU, sonar, challenge */
    /* decoded into local structs (memcpy): no getter reads a wide field from an element of
     * the packed mavlink_message_t array (misaligned: traps on 32-bit ARM) */
    mavlink_heartbeat_t hb; mavlink_servo_output_raw_t so; mavlink_timesync_t ts;
    mavlink_sys_status_t ss; mavlink_highres_imu_t imu; mavlink_distance_sensor_t ds;
    mavlink_optical_flow_rad_t fl;
    CHECK(ms[0].msgid == MAVLINK_MSG_ID_HEARTBEAT);
    mavlink_msg_heartbeat_decode(&ms[0], &hb);
    CHECK(hb.custom_mode == (RELAY_DISARMED | RELAY_STATUS_LOCKED));
    CHECK(ms[2].msgid == MAVLINK_MSG_ID_SERVO_OUTPUT_RAW);
    mavlink_msg_servo_output_raw_decode(&ms[2], &so);
    CHECK(so.servo1_raw == 0 && so.port == (RELAY_DISARMED | RELAY_STATUS_LOCKED));
    CHECK(ms[5].msgid == MAVLINK_MSG_ID_TIMESYNC);
    mavlink_msg_timesync_decode(&ms[5], &ts);
    CHECK(ts.tc1 == 0 && ts.ts1 == (int64_t)NONCE_A);
    CHECK(ms[1].msgid == MAVLINK_MSG_ID_SYS_STATUS);
    mavlink_msg_sys_status_decode(&ms[1], &ss);
    CHECK(ss.voltage_battery == 3900);
    CHECK(ms[3].msgid == MAVLINK_MSG_ID_HIGHRES_IMU);
    mavlink_msg_highres_imu_decode(&ms[3], &imu);
    CHECK(fabsf(imu.zacc + 9.81f) < 1e-6f);
    CHECK(fabsf(imu.xgyro - 0.1f) < 1e-6f);
    CHECK(fabsf(imu.pressure_alt - 1.25f) < 1e-6f);
    CHECK(ms[4].msgid == MAVLINK_MSG_ID_DISTANCE_SENSOR);
    mavlink_msg_distance_sensor_decode(&ms[4], &ds);
    CHECK(ds.current_distance == 123 && ds.signal_quality == 100);
    a.sonar_new = 0;
    relay_step(&R, &a, &c); relay_step(&R, &a, &c);
    a.flow_new = 1;
    relay_step(&R, &a, &c);                                   /* tick 3: flow, 3 ticks integrated */
    n = parse_out(ms, 8, &ok);
    CHECK(n == 2 && ok == 2);
    CHECK(ms[0].msgid == MAVLINK_MSG_ID_HIGHRES_IMU);
    mavlink_msg_highres_imu_decode(&ms[0], &imu);
    CHECK(imu.time_usec == 15000);
    CHECK(ms[1].msgid == MAVLINK_MSG_ID_OPTICAL_FLOW_RAD);
    mavlink_msg_optical_flow_rad_decode(&ms[1], &fl);
    CHECK(fl.integration_time_us == 20000);
    /* 4 ticks of 0.2 rad/s x 5 ms since start (the first flow sample integrates from tick 0) */
    CHECK(fabsf(fl.integrated_x - 4 * 0.2f * 0.005f) < 1e-6f);
    CHECK(fabsf(fl.integrated_xgyro - 4 * 0.1f * 0.005f) < 1e-6f);
    CHECK(fl.quality == 200);
}

/* The TIMESYNC reply to the service's request (tc1 = 0) in the newest outbound datagram. */
static int reply_in_out(int64_t *tc1, int64_t *ts1) {
    mavlink_message_t ms[8]; int ok = 0;
    int n = parse_out(ms, 8, &ok);
    for (int i = 0; i < n; i++) {
        if (ms[i].msgid != MAVLINK_MSG_ID_TIMESYNC) continue;
        mavlink_timesync_t t; mavlink_msg_timesync_decode(&ms[i], &t); /* memcpy: see above */
        if (t.tc1 != 0) { *tc1 = t.tc1; *ts1 = t.ts1; return ok == n; }
    }
    return 0;
}

static void test_timesync_answered(void) {
    boot(0, NONCE_A, true);          /* answered while locked too (lab check, RTT) */
    HAL_acquisition_t a = level();
    uint8_t b[300]; int n = gcs_timesync(b, 0, 123456789, KEY, 1, ++gcs_ts);
    q_push(&inq, b, n);
    /* tick 0: the reply goes out first (its own datagram), then the sensors */
    HAL_command_t c; relay_step(&R, &a, &c);
    CHECK(R.stats.timesync_replies == 1);
    int64_t tc1 = 0, ts1 = 0;
    outq.tail--;                     /* the datagram before the sensors' */
    CHECK(reply_in_out(&tc1, &ts1) && ts1 == 123456789);
    CHECK(tc1 > 0);                  /* at tick 0 too: a reply never looks like a request */
    outq.tail++; outq.head = outq.tail;
    CHECK(R.locked);                 /* a request is not an answer to the challenge */
    q_push(&inq, b, n);              /* a replay: dropped */
    tick(&a);
    CHECK(R.stats.replayed == 1 && R.stats.timesync_replies == 1);
}

static void test_locked_at_boot_challenges(void) {
    boot(0, NONCE_A, true);
    HAL_acquisition_t a = level();
    int challenges = 0, at_right_ticks = 1, signed_ok = 1, port_locked = 1;
    int16_t max_motor = 0;
    for (int k = 0; k < 100; k++) {
        send_cmd(HALF, 1, (uint64_t)k * 5000);              /* armed, authentic: dropped */
        HAL_command_t c; memset(&c, 0x7f, sizeof(c));
        uint32_t t = R.tick;
        relay_step(&R, &a, &c);
        for (int i = 0; i < 4; i++) if (c.motors_speed[i] > max_motor) max_motor = c.motors_speed[i];
        int64_t n = 0; int ok = 0;
        if (challenge_in_out(&n, &ok)) {
            challenges++;
            at_right_ticks &= (t % RELAY_CHALLENGE_TICKS == 0) && n == (int64_t)NONCE_A;
            signed_ok &= ok;
        } else {
            at_right_ticks &= t % RELAY_CHALLENGE_TICKS != 0;
        }
        port_locked &= (relay_status_port(&R) & RELAY_STATUS_LOCKED) != 0;
        outq.head = outq.tail;
    }
    CHECK(challenges == 5 && at_right_ticks && signed_ok && R.stats.challenge_sent == 5);
    CHECK(max_motor == 0 && R.mode == RELAY_DISARMED && port_locked && R.locked);
    CHECK(R.stats.cmd_locked == 100 && R.stats.cmd_accepted == 0);
    CHECK(R.stats.rx_packets == 100);                        /* authentic, just not obeyed */
}

static void test_challenge_response_unlocks(void) {
    boot(0, NONCE_A, true);
    HAL_acquisition_t a = level();
    for (int k = 0; k < 7; k++) tick(&a);
    CHECK(answer_challenge(&a) == (int64_t)NONCE_A);         /* tick 20 */
    const uint64_t t0 = gcs_ts;                              /* the response's signature ts */
    HAL_command_t c; relay_step(&R, &a, &c);
    CHECK(!R.locked && R.session_ts == t0 && R.session_tick == 21);
    CHECK(R.session_key[0] == 255 && R.session_key[1] == 190 && R.session_key[2] == 0);
    /* the status change is reported at once: SERVO_OUTPUT_RAW.port without the locked bit */
    mavlink_message_t ms[8]; int ok = 0, n = parse_out(ms, 8, &ok), servo = 0;
    for (int i = 0; i < n; i++)
        if (ms[i].msgid == MAVLINK_MSG_ID_SERVO_OUTPUT_RAW)
            servo = 1 + mavlink_msg_servo_output_raw_get_port(&ms[i]);
    CHECK(servo == 1 + RELAY_DISARMED);
    outq.head = outq.tail;
    send_cmd(HALF, 1, 0);
    c = tick(&a);
    CHECK(R.mode == RELAY_ARMED && c.motors_speed[0] == 250 && R.stats.cmd_accepted == 1);
    /* no more challenges once the session is up; a late answer to one changes nothing */
    uint32_t sent = R.stats.challenge_sent;
    for (int k = 0; k < 60; k++) {
        send_cmd(HALF, 1, 5000 + (uint64_t)k * 5000);
        relay_step(&R, &a, &c);
        int64_t nn; int sok;
        CHECK(!challenge_in_out(&nn, &sok));
        outq.head = outq.tail;
    }
    CHECK(R.stats.challenge_sent == sent && c.motors_speed[0] == 250);
    send_timesync(999, (int64_t)NONCE_A);
    tick(&a);
    CHECK(!R.locked && R.session_ts == t0 && R.stats.challenge_bad == 0);
}

static void test_bad_responses_do_not_unlock(void) {
    boot(0, NONCE_A, true);
    HAL_acquisition_t a = level();
    send_hello();                                            /* the relay now sends to A */
    HAL_command_t c; relay_step(&R, &a, &c);                 /* tick 0: a challenge */
    const uint8_t *own_challenge = outq.buf[(outq.tail - 1) % QN];
    int own_len = outq.len[(outq.tail - 1) % QN];
    uint8_t reflected[RELAY_MAX_DATAGRAM]; memcpy(reflected, own_challenge, (size_t)own_len);
    outq.head = outq.tail;
    uint8_t b[300]; int n;
    send_timesync(424242, (int64_t)NONCE_A + 1);             /* wrong nonce */
    send_timesync(424242, (int64_t)NONCE_B);                 /* an earlier boot's nonce */
    n = gcs_timesync(b, 424242, (int64_t)NONCE_A, KEY, 0, 0); /* unsigned */
    q_push(&inq, b, n);
    uint8_t wrong[32]; memcpy(wrong, KEY, 32); wrong[31] ^= 0x55;
    n = gcs_timesync(b, 424242, (int64_t)NONCE_A, wrong, 1, ++gcs_ts); /* forged */
    q_push(&inq, b, n);
    n = gcs_timesync(b, 424242, (int64_t)NONCE_A, KEY, 1, ++gcs_ts); /* flipped byte */
    b[14] ^= 0x01;
    q_push(&inq, b, n);
    /* our own challenge sent back (it verifies: one key both ways) */
    q_push(&inq, reflected, own_len);
    /* what our reply to it would be (tc1 != 0, ts1 = N, signed as us) */
    gcs_signing(KEY, 1, ++gcs_ts, 1);
    mavlink_message_t m;
    mavlink_msg_timesync_pack_chan(1, MAV_COMP_ID_AUTOPILOT1, CH_GCS, &m, 5000000, (int64_t)NONCE_A);
    q_push(&inq, b, gcs_finish(b, &m));
    uint32_t replies = R.stats.timesync_replies;
    for (int k = 0; k < 40; k++) {
        send_cmd(HALF, 1, (uint64_t)k * 5000);
        c = tick(&a);
        CHECK(c.motors_speed[0] == 0);
    }
    CHECK(R.locked && R.mode == RELAY_DISARMED && R.stats.cmd_accepted == 0);
    CHECK(R.stats.challenge_bad == 2 && R.stats.unsigned_dropped == 1);
    CHECK(R.stats.bad_signature == 1);          /* the flipped byte fails the CRC already */
    CHECK(R.stats.rx_packets == 1 + 2 + 40);    /* hello, the two wrong nonces, the commands */
    CHECK(R.stats.own_dropped == 5 + 1);        /* the reflected datagram (HB, SYS_STATUS,
                                                   SERVO, IMU, challenge) and the reply */
    CHECK(R.stats.timesync_replies == replies); /* the reflected challenge was not answered */
    CHECK(R.stats.cmd_locked == 40);
    /* the real answer still works */
    answer_challenge(&a); tick(&a);
    CHECK(!R.locked);
    send_cmd(HALF, 1, 500000); c = tick(&a);
    CHECK(c.motors_speed[0] == 250);

    /* a HAL without entropy (nonce 0, or only the top bit): no challenge, locked for good */
    const uint64_t no_entropy[2] = {0, 0x8000000000000000ull};
    for (int j = 0; j < 2; j++) {
        boot(0, no_entropy[j], true);
        CHECK(R.nonce == 0);
        int any = 0;
        for (int k = 0; k < 60; k++) {
            relay_step(&R, &a, &c);
            int64_t nn; int sok; any |= challenge_in_out(&nn, &sok);
            outq.head = outq.tail;
            if (k == 10) send_timesync(424242, 0);
            if (k == 11) send_timesync(424242, (int64_t)(no_entropy[j] & RELAY_NONCE_MASK));
            if (k > 20) send_cmd(HALF, 1, (uint64_t)k * 5000);
        }
        CHECK(!any && R.locked && R.stats.challenge_bad == 2 && c.motors_speed[0] == 0);
        CHECK(R.stats.challenge_sent == 0 && R.stats.cmd_accepted == 0);
    }
    /* all 64 bits set: N = 2^63 - 1, the largest positive int64 */
    boot(0, 0xFFFFFFFFFFFFFFFFull, true);
    send_hello();
    relay_step(&R, &a, &c);
    int64_t nn = 0; int sok = 0;
    CHECK(challenge_in_out(&nn, &sok) && nn == INT64_MAX && sok);
}

/* Everything the service sent during one boot, byte for byte (what a listener records). */
#define CAP_N 64
static uint8_t cap_buf[CAP_N][300];
static int cap_len[CAP_N], cap_n;
static void capture_last_pushed(void) {
    int i = (inq.tail - 1) % QN;
    memcpy(cap_buf[cap_n], inq.buf[i], (size_t)inq.len[i]);
    cap_len[cap_n++] = inq.len[i];
}

static void test_recorded_session_replayed_after_reboot(void) {
    HAL_acquisition_t a = level();
    HAL_command_t c;
    cap_n = 0;
    /* boot 1: commands before the session (dropped), the answer, then a flight */
    boot(0, NONCE_A, true);
    for (int k = 0; k < 3; k++) { send_cmd(HALF, 1, (uint64_t)k * 5000); capture_last_pushed(); tick(&a); }
    answer_challenge(&a); capture_last_pushed();
    int16_t flew = 0;
    for (int k = 0; k < 40; k++) {
        send_cmd(HALF, 1, 20000 + (uint64_t)k * 5000); capture_last_pushed();
        c = tick(&a);
        if (c.motors_speed[0] > flew) flew = c.motors_speed[0];
    }
    send_cmd(HALF, 0, 300000); capture_last_pushed(); tick(&a);
    CHECK(flew == 250 && R.stats.cmd_accepted == 41 && R.mode == RELAY_DISARMED);
    CHECK(cap_n == 45);

    /* boot 2 (a new nonce, every stream forgotten): the recording, replayed byte for byte
     * one datagram a tick, then again all at once */
    boot(0, NONCE_B, true);
    int16_t max_motor = 0; int armed = 0;
    for (int k = 0; k < cap_n; k++) {
        q_push(&inq, cap_buf[k], cap_len[k]);
        c = tick(&a);
        for (int i = 0; i < 4; i++) if (c.motors_speed[i] > max_motor) max_motor = c.motors_speed[i];
        armed |= R.mode != RELAY_DISARMED;
    }
    CHECK(R.stats.rx_packets == 45);            /* all authentic ... */
    CHECK(R.stats.challenge_bad == 1);          /* ... the answer was to boot 1's nonce */
    CHECK(R.stats.cmd_locked == 44 && R.stats.cmd_accepted == 0);
    for (int k = 0; k < cap_n; k++) q_push(&inq, cap_buf[k], cap_len[k]);
    for (int k = 0; k < 30; k++) {
        c = tick(&a);
        for (int i = 0; i < 4; i++) if (c.motors_speed[i] > max_motor) max_motor = c.motors_speed[i];
        armed |= R.mode != RELAY_DISARMED;
    }
    CHECK(R.stats.replayed == 45);              /* the second pass: per-stream timestamps */
    CHECK(max_motor == 0 && !armed && R.locked && R.stats.cmd_accepted == 0);

    /* the live service still gets in; after that the recording is refused as before */
    CHECK(answer_challenge(&a) == (int64_t)NONCE_B);
    tick(&a);
    CHECK(!R.locked);
    for (int k = 0; k < cap_n; k++) q_push(&inq, cap_buf[k], cap_len[k]);
    for (int k = 0; k < 30; k++) {
        c = tick(&a);
        for (int i = 0; i < 4; i++) if (c.motors_speed[i] > max_motor) max_motor = c.motors_speed[i];
        armed |= R.mode != RELAY_DISARMED;
    }
    CHECK(max_motor == 0 && !armed && R.stats.cmd_accepted == 0 && R.stats.replayed == 90);
    send_cmd(HALF, 1, 1); c = tick(&a);
    CHECK(R.mode == RELAY_ARMED && c.motors_speed[0] == 250);
}

static void test_commands_at_or_before_t0_dropped(void) {
    boot(0, NONCE_A, true);
    HAL_acquisition_t a = level();
    HAL_command_t c; relay_step(&R, &a, &c);                 /* tick 0: the challenge */
    outq.head = outq.tail;
    /* one datagram: a command recorded earlier on another link, the answer (T0), then a
     * command of the session's stream */
    uint8_t dg[RELAY_MAX_DATAGRAM]; int used = 0;
    const uint64_t t0 = gcs_ts + 100;
    used += gcs_cmd_from(dg + used, HALF, 1, 0, KEY, 1, t0 - 50, 255, 3);
    used += gcs_timesync(dg + used, 424242, (int64_t)NONCE_A, KEY, 1, t0);
    used += gcs_cmd_from(dg + used, HALF, 1, 5000, KEY, 1, t0 + 1, 255, 0);
    q_push(&inq, dg, used);
    c = tick(&a);
    CHECK(!R.locked && R.session_ts == t0);
    CHECK(R.stats.cmd_locked == 1 && R.stats.cmd_accepted == 1 && c.motors_speed[0] == 250);
    /* after the session: older or equal on the session's stream (replayed), <= T0 on
     * another stream or system, or newer but not the session's stream (not the owner) */
    uint8_t b[300]; int n;
    n = gcs_cmd_from(b, HALF, 0, 10000, KEY, 1, t0, 255, 0); q_push(&inq, b, n);
    n = gcs_cmd_from(b, HALF, 0, 10000, KEY, 1, t0 - 1, 255, 0); q_push(&inq, b, n);
    n = gcs_cmd_from(b, HALF, 0, 10000, KEY, 1, t0, 255, 4); q_push(&inq, b, n);
    n = gcs_cmd_from(b, HALF, 0, 10000, KEY, 1, t0 - 1000, 254, 0); q_push(&inq, b, n);
    n = gcs_cmd_from(b, HALF, 0, 10000, KEY, 1, t0 + 5, 255, 3); q_push(&inq, b, n);
    c = tick(&a);
    /* (the three others are authentic, but not the owner's: counted, answered with a
     * control report, never obeyed) */
    CHECK(R.stats.replayed == 2 && R.stats.cmd_not_owner == 3 && R.stats.cmd_outside_session == 0);
    CHECK(R.stats.cmd_accepted == 1 && R.mode == RELAY_ARMED && c.motors_speed[0] == 250);
    gcs_ts = t0 + 10;
    send_cmd(HALF, 0, 15000); c = tick(&a);                  /* the session's: obeyed */
    CHECK(R.mode == RELAY_DISARMED && c.motors_speed[0] == 0 && R.stats.cmd_accepted == 2);
}

static void test_unsigned_mode_has_no_session(void) {
    boot(0, 0, false);                                       /* no key, no nonce */
    HAL_acquisition_t a = level();
    CHECK(!R.locked && relay_status_port(&R) == RELAY_DISARMED);
    uint8_t b[300]; int n = gcs_cmd(b, HALF, 1, 0, KEY, 0, 0);
    q_push(&inq, b, n);
    HAL_command_t c; memset(&c, 0, sizeof(c));
    int any = 0;
    relay_step(&R, &a, &c);
    CHECK(R.mode == RELAY_ARMED && c.motors_speed[0] == 250);   /* the first tick, as ever */
    for (int k = 0; k < 60; k++) {
        n = gcs_cmd(b, HALF, 1, 5000 + (uint64_t)k * 5000, KEY, 0, 0); q_push(&inq, b, n);
        if (k == 5) { n = gcs_timesync(b, 99, 12345, KEY, 0, 0); q_push(&inq, b, n); }
        relay_step(&R, &a, &c);
        int64_t nn; int sok; any |= challenge_in_out(&nn, &sok);
        outq.head = outq.tail;
    }
    CHECK(!any && R.stats.challenge_sent == 0 && R.stats.challenge_bad == 0);
    CHECK(R.stats.cmd_locked == 0 && R.stats.cmd_accepted == 61 && c.motors_speed[0] == 250);
    CHECK(!R.locked && (relay_status_port(&R) & RELAY_STATUS_LOCKED) == 0);
}

/* ---------------------------------------------------------------- control authority */
/* A service-side client: its address (ADDR index), MAVLink identity and signing stream. */
typedef struct { int who; uint8_t sysid, compid, link; uint64_t ts; uint64_t t_us; } client_t;
static client_t client(int who, uint8_t link, uint64_t ts) {
    client_t c = {who, 255, 190, link, ts, 0}; return c; }

static int c_pack_push(client_t *cl, mavlink_message_t *m) {
    uint8_t b[300]; int n = gcs_finish(b, m);
    int saved = g_from; g_from = cl->who; q_push(&inq, b, n); g_from = saved;
    return n;
}
static void c_cmd(client_t *cl, const float c4[4], int armed) {
    float controls[16] = {0}; memcpy(controls, c4, 4 * sizeof(float));
    gcs_signing(KEY, R.cfg.signing, ++cl->ts, cl->link);
    mavlink_message_t m; cl->t_us += 5000;
    mavlink_msg_hil_actuator_controls_pack_chan(cl->sysid, cl->compid, CH_GCS, &m, cl->t_us,
                                                controls, armed ? MAV_MODE_FLAG_SAFETY_ARMED : 0, 0);
    c_pack_push(cl, &m);
}
static void c_hb(client_t *cl) {
    gcs_signing(KEY, R.cfg.signing, ++cl->ts, cl->link);
    mavlink_message_t m;
    mavlink_msg_heartbeat_pack_chan(cl->sysid, cl->compid, CH_GCS, &m, MAV_TYPE_GCS,
                                    MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE);
    c_pack_push(cl, &m);
}
static void c_timesync(client_t *cl, int64_t tc1, int64_t ts1) {
    gcs_signing(KEY, R.cfg.signing, ++cl->ts, cl->link);
    mavlink_message_t m;
    mavlink_msg_timesync_pack_chan(cl->sysid, cl->compid, CH_GCS, &m, tc1, ts1);
    c_pack_push(cl, &m);
}
/* The kill (spider_link.control.kill_command); returns its bytes in out (for replays). */
static int c_kill(client_t *cl, uint8_t *out) {
    gcs_signing(KEY, R.cfg.signing, ++cl->ts, cl->link);
    mavlink_message_t m;
    mavlink_msg_command_long_pack_chan(cl->sysid, cl->compid, CH_GCS, &m, 1, 1, 400, 0, 0.0f,
                                       21196.0f, 0, 0, 0, 0, 0);
    uint8_t b[300]; int n = gcs_finish(b, &m);
    if (out) memcpy(out, b, (size_t)n);
    int saved = g_from; g_from = cl->who; q_push(&inq, b, n); g_from = saved;
    return n;
}

/* The owner's release (spider_link.control.release_command). */
static void c_release(client_t *cl) {
    gcs_signing(KEY, R.cfg.signing, ++cl->ts, cl->link);
    mavlink_message_t m;
    mavlink_msg_command_long_pack_chan(cl->sysid, cl->compid, CH_GCS, &m, 1, 1, 31012, 0, 0.0f,
                                       0, 0, 0, 0, 0, 0);
    c_pack_push(cl, &m);
}

/* What the relay sent since the last flush, per destination. */
typedef struct {
    int datagrams, msgs, signed_ok, heartbeats, imu, servo, reports, kill_acks, ts_replies,
        challenges;
    mavlink_command_ack_t report;      /* the last control report */
    mavlink_heartbeat_t hb;            /* the last HEARTBEAT */
    mavlink_servo_output_raw_t servo_last;
    int64_t challenge;                 /* ts1 of the last challenge */
} seen_t;
static seen_t seen_by(int who) {
    seen_t s; memset(&s, 0, sizeof(s));
    mavlink_get_channel_status(MAVLINK_COMM_3)->signing = NULL;
    for (int d = outq.head; d < outq.tail; d++) {
        if (!addr_is(&outq.addr[d % QN], who)) continue;
        s.datagrams++;
        const uint8_t *b = outq.buf[d % QN]; int len = outq.len[d % QN];
        mavlink_status_t st; mavlink_message_t m;
        for (int i = 0; i < len; i++) {
            if (mavlink_parse_char(MAVLINK_COMM_3, b[i], &m, &st) != MAVLINK_FRAMING_OK) continue;
            uint8_t fb[MAVLINK_MAX_PACKET_LEN]; uint16_t fl = mavlink_msg_to_send_buffer(fb, &m);
            s.signed_ok += relay_signature_ok(KEY, fb, fl); s.msgs++;
            if (m.msgid == MAVLINK_MSG_ID_HEARTBEAT) { s.heartbeats++; mavlink_msg_heartbeat_decode(&m, &s.hb); }
            if (m.msgid == MAVLINK_MSG_ID_HIGHRES_IMU) s.imu++;
            if (m.msgid == MAVLINK_MSG_ID_SERVO_OUTPUT_RAW) {
                s.servo++; mavlink_msg_servo_output_raw_decode(&m, &s.servo_last); }
            if (m.msgid == MAVLINK_MSG_ID_TIMESYNC) {
                mavlink_timesync_t t; mavlink_msg_timesync_decode(&m, &t);
                if (t.tc1 == 0) { s.challenges++; s.challenge = t.ts1; } else s.ts_replies++;
            }
            if (m.msgid == MAVLINK_MSG_ID_COMMAND_ACK) {
                mavlink_command_ack_t ack; mavlink_msg_command_ack_decode(&m, &ack);
                if (ack.command == RELAY_CONTROL_REPORT_COMMAND) { s.reports++; s.report = ack; }
                if (ack.command == RELAY_KILL_COMMAND && ack.result == MAV_RESULT_ACCEPTED) s.kill_acks++;
            }
        }
        mavlink_reset_channel_status(MAVLINK_COMM_3);
    }
    return s;
}
static HAL_command_t step(const HAL_acquisition_t *a) {
    HAL_command_t c; memset(&c, 0x7f, sizeof(c)); relay_step(&R, a, &c); return c; }
static void flush_out(void) { outq.head = outq.tail; }

/* Run to the next challenge (sent to `cl`'s address) and answer it from `cl`; the answer is
 * read on the next tick. Returns the nonce answered (0: no challenge reached cl). */
static int64_t c_answer(client_t *cl, const HAL_acquisition_t *a) {
    for (int k = 0; k < 2 * (int)RELAY_CHALLENGE_TICKS; k++) {
        step(a);
        seen_t s = seen_by(cl->who);
        flush_out();
        if (s.challenges) { c_timesync(cl, 424242, s.challenge); return s.challenge; }
    }
    return 0;
}
/* The owner reported in a control report: sysid | link << 8 | port << 16, as an int32. */
static int report_names(const mavlink_command_ack_t *r, uint8_t compid, uint8_t sysid,
                        uint8_t link, uint16_t port) {
    uint32_t p; memcpy(&p, &r->result_param2, 4);
    return r->progress == compid && (p & 0xFF) == sysid && ((p >> 8) & 0xFF) == link &&
           (p >> 16) == port;
}

static const float FULL[4] = {1.0f, 1.0f, 1.0f, 1.0f};

static void test_owner_gets_the_stream_others_get_reports(void) {
    boot(0, NONCE_A, true);
    HAL_acquisition_t a = level();
    client_t ca = client(A, 7, 800000000000ull), cb = client(B, 9, 800000100000ull);
    /* nothing heard: the relay sends nowhere (a challenge goes out with no address) */
    step(&a);
    CHECK(outq.tail == 0 && R.stats.challenge_sent == 1);
    /* free (locked): the stream goes to whoever spoke last — B, then A */
    c_hb(&cb); step(&a);
    CHECK(seen_by(B).imu == 1 && seen_by(A).datagrams == 0); flush_out();
    c_hb(&ca); step(&a);
    CHECK(seen_by(A).imu == 1 && seen_by(B).datagrams == 0); flush_out();
    /* A answers the challenge: A (address + stream) owns the relay */
    CHECK(c_answer(&ca, &a) == (int64_t)NONCE_A);
    step(&a); flush_out();
    CHECK(!R.locked && R.have_owner && addr_is(&R.owner_addr, A));
    CHECK(R.owner_key[0] == 255 && R.owner_key[1] == 190 && R.owner_key[2] == 7);
    CHECK(R.stats.owner_claims == 1);
    /* A flies; B sends armed full thrust and heartbeats every tick, and asks for the time */
    int a_imu = 0, b_stream = 0, b_reports = 0, b_hb = 0, b_report_ok = 1, motors_ok = 1;
    int a_reports = 0, ticks = 100;
    c_cmd(&ca, HALF, 1); step(&a); flush_out();
    CHECK(R.mode == RELAY_ARMED);
    uint32_t not_owner0 = R.stats.cmd_not_owner;
    for (int k = 0; k < ticks; k++) {
        c_cmd(&ca, HALF, 1);
        if (k % 3 == 0) c_hb(&cb);                           /* the report's slot: HB first */
        c_cmd(&cb, FULL, 1);
        if (k == 50) c_timesync(&cb, 0, 4711);
        HAL_command_t c = step(&a);
        motors_ok &= c.motors_speed[0] == 250 && c.motors_speed[2] == 500 && c.motors_speed[3] == 0;
        seen_t sa = seen_by(A), sb = seen_by(B);
        a_imu += sa.imu; a_reports += sa.reports;
        b_stream += sb.imu + sb.servo;
        b_hb += sb.heartbeats; b_reports += sb.reports;
        if (sb.reports) {
            /* names A: component 190, system 255, link 7, port 40000; armed: DENIED */
            b_report_ok &= report_names(&sb.report, 190, 255, 7, 40000) &&
                           sb.report.result == MAV_RESULT_DENIED &&
                           sb.report.target_system == 255 && sb.report.target_component == 190;
        }
        if (k == 50) CHECK(sb.ts_replies == 1 && sa.ts_replies == 0);
        flush_out();
    }
    CHECK(motors_ok && R.mode == RELAY_ARMED);               /* B never moved a motor */
    CHECK(a_imu == ticks && a_reports == 0);                 /* A: every tick, no gap */
    CHECK(b_stream == 0);                                    /* B: no sensor stream */
    CHECK(R.stats.cmd_not_owner - not_owner0 == (uint32_t)ticks);
    CHECK(b_reports == ticks / (int)RELAY_REPORT_TICKS && b_report_ok); /* 1 per 100 ms */
    CHECK(b_hb == 2);                   /* ticks 0 and 60: our HEARTBEAT with the report */
    CHECK(R.stats.timesync_replies == 1 && R.have_owner && addr_is(&R.owner_addr, A));
    /* not armed: TEMPORARILY_REJECTED; a HEARTBEAT from B: our HEARTBEAT + the report */
    c_cmd(&ca, HALF, 0);
    for (int k = 0; k < 25; k++) step(&a);
    flush_out();
    c_hb(&cb); step(&a);
    seen_t sb = seen_by(B); flush_out();
    CHECK(R.mode == RELAY_DISARMED && sb.reports == 1 && sb.heartbeats == 1 && sb.imu == 0);
    CHECK(sb.report.result == MAV_RESULT_TEMPORARILY_REJECTED && sb.signed_ok == sb.msgs);
    CHECK((sb.hb.custom_mode & 3u) == RELAY_DISARMED);
    /* the owner's stream from another address (a restarted service, same link id, new port;
     * or another host with A's port) is not the owner */
    client_t a_moved = ca; a_moved.who = C;
    for (int k = 0; k < (int)RELAY_REPORT_TICKS; k++) step(&a); /* the report rate limit */
    flush_out();
    c_cmd(&a_moved, FULL, 1);
    HAL_command_t c = step(&a);
    CHECK(c.motors_speed[0] == 0 && R.mode == RELAY_DISARMED && seen_by(C).reports == 1);
    CHECK(seen_by(C).imu == 0 && seen_by(A).imu == 1);
    flush_out();
}

static void test_unsigned_first_command_claims(void) {
    boot(0, 0, false);
    HAL_acquisition_t a = level();
    client_t ca = client(A, 0, 0), cb = client(B, 0, 0);
    c_hb(&ca); step(&a); CHECK(seen_by(A).imu == 1); flush_out();
    c_hb(&cb); step(&a); CHECK(seen_by(B).imu == 1 && seen_by(A).imu == 0); flush_out();
    CHECK(!R.have_owner);                                    /* heartbeats never claim */
    c_timesync(&cb, 0, 5); step(&a); flush_out();
    CHECK(!R.have_owner && R.stats.timesync_replies == 1);   /* nor TIMESYNC requests */
    const float bad[4] = {NAN, 0, 0, 0};
    c_cmd(&cb, bad, 1); step(&a); flush_out();
    CHECK(!R.have_owner && R.stats.cmd_invalid == 1);        /* an invalid command neither */
    c_cmd(&ca, HALF, 1);
    HAL_command_t c = step(&a);
    CHECK(R.have_owner && addr_is(&R.owner_addr, A) && c.motors_speed[0] == 250);
    CHECK(seen_by(A).imu == 1); flush_out();
    int b_stream = 0, ok = 1, reports = 0;
    for (int k = 0; k < 40; k++) {
        c_cmd(&ca, HALF, 1); c_cmd(&cb, FULL, 1); c_hb(&cb);
        c = step(&a);
        ok &= c.motors_speed[0] == 250;
        seen_t sb = seen_by(B);
        b_stream += sb.imu; reports += sb.reports;
        if (sb.reports) ok &= report_names(&sb.report, 190, 255, 0, 40000);
        flush_out();
    }
    CHECK(ok && b_stream == 0 && reports == 2 && R.stats.cmd_not_owner == 40);
    /* A disarms and goes silent: released after 2 s; B's first command claims it */
    c_cmd(&ca, HALF, 0); step(&a);                           /* A's last packet */
    for (int k = 0; k < (int)RELAY_RELEASE_TICKS - 1; k++) step(&a);
    CHECK(R.have_owner);                                     /* 399 ticks later */
    step(&a); flush_out();
    CHECK(!R.have_owner && !R.locked && R.stats.owner_releases == 1);
    c_cmd(&cb, HALF, 1); c = step(&a);
    CHECK(R.have_owner && addr_is(&R.owner_addr, B) && c.motors_speed[0] == 250);
    flush_out();
}

static void test_kill_from_any_key_holder(void) {
    boot(0, NONCE_A, true);
    HAL_acquisition_t a = level();
    client_t ca = client(A, 7, 800000000000ull), cb = client(B, 9, 800000100000ull);
    c_hb(&ca); c_answer(&ca, &a); step(&a); flush_out();
    CHECK(R.have_owner && addr_is(&R.owner_addr, A));
    c_cmd(&ca, HALF, 1); HAL_command_t c = step(&a); flush_out();
    CHECK(R.mode == RELAY_ARMED && c.motors_speed[0] == 250);
    /* B (not the owner) kills: motors off in this very tick, ACK to B, status at once */
    uint8_t kill[300]; int kill_n;
    c_cmd(&ca, HALF, 1);
    kill_n = c_kill(&cb, kill);
    c = step(&a);
    seen_t sa = seen_by(A), sb = seen_by(B); flush_out();
    CHECK(c.motors_speed[0] == 0 && c.motors_speed[2] == 0 && R.mode == RELAY_CUT);
    CHECK(R.cut_reason == RELAY_CUT_KILL && R.stats.kills == 1);
    CHECK(sb.kill_acks == 1 && sb.imu == 0);
    CHECK(sa.heartbeats == 1 && sa.hb.custom_mode == (RELAY_CUT | (RELAY_CUT_KILL << 8)));
    CHECK(sa.servo == 1 && sa.servo_last.port == (RELAY_CUT | RELAY_STATUS_KILL));
    /* latched: A's armed commands do not restart the motors */
    int max_motor = 0;
    for (int k = 0; k < 30; k++) { c_cmd(&ca, HALF, 1); c = step(&a); if (c.motors_speed[0] > max_motor) max_motor = c.motors_speed[0]; }
    flush_out();
    CHECK(max_motor == 0 && R.mode == RELAY_CUT);
    /* the kill replayed byte for byte: refused (it would be refused as a stream too) */
    g_from = B; q_push(&inq, kill, kill_n); g_from = A;
    c_cmd(&ca, HALF, 0);                                     /* A's disarm clears the cut */
    step(&a); flush_out();
    CHECK(R.mode == RELAY_DISARMED && R.cut_reason == 0 && R.stats.kills == 1);
    /* a disarmed command before a kill in the same datagram does not clear it */
    c_cmd(&ca, HALF, 1); step(&a); flush_out();
    CHECK(R.mode == RELAY_ARMED);
    c_cmd(&ca, HALF, 0); c_kill(&ca, NULL);                  /* the owner may kill too */
    step(&a); flush_out();
    CHECK(R.mode == RELAY_CUT && R.stats.kills == 2);
    for (int k = 0; k < 5; k++) step(&a);                    /* the old disarm is not after it */
    CHECK(R.mode == RELAY_CUT);
    c_cmd(&ca, HALF, 0); step(&a); flush_out();
    CHECK(R.mode == RELAY_DISARMED);
    /* a new stream's kill older than the newest authentic timestamp - 60 s: never acts */
    client_t old = client(B, 30, ca.ts - RELAY_NEW_STREAM_MAX_AGE - 10);
    c_kill(&old, NULL); c = step(&a); flush_out();
    CHECK(R.mode == RELAY_DISARMED && R.stats.stream_too_old == 1 && R.stats.kills == 2);
    /* recorded before the session opened (a stream this boot never saw, < 60 s old, e.g.
     * from an earlier boot): the T0 floor refuses it */
    client_t before = client(B, 31, R.session_ts - 100);
    c_kill(&before, NULL); step(&a); flush_out();
    CHECK(R.mode == RELAY_DISARMED && R.stats.kill_refused == 1 && R.stats.kills == 2);
    /* forged: nothing */
    uint8_t wrong[32]; memcpy(wrong, KEY, 32); wrong[3] ^= 1;
    gcs_signing(wrong, 1, cb.ts + 1000, cb.link);
    mavlink_message_t m;
    mavlink_msg_command_long_pack_chan(255, 190, CH_GCS, &m, 1, 1, 400, 0, 0.0f, 21196.0f, 0, 0, 0, 0, 0);
    uint8_t fb[300]; int fn = gcs_finish(fb, &m); g_from = B; q_push(&inq, fb, fn); g_from = A;
    step(&a); flush_out();
    CHECK(R.mode == RELAY_DISARMED && R.stats.kills == 2);
    /* a plain disarm (param2 = 0) is not a kill */
    gcs_signing(KEY, 1, ++cb.ts, cb.link);
    mavlink_msg_command_long_pack_chan(255, 190, CH_GCS, &m, 1, 1, 400, 0, 0.0f, 0.0f, 0, 0, 0, 0, 0);
    fn = gcs_finish(fb, &m); g_from = B; q_push(&inq, fb, fn); g_from = A;
    step(&a); flush_out();
    CHECK(R.mode == RELAY_DISARMED && R.stats.kills == 2);
}

static void test_release_relocks_with_a_fresh_nonce(void) {
    CHECK(relay_derive_nonce(NONCE_A, 1) == 0x067ff37759348e7aull);   /* hashlib, by hand */
    CHECK(relay_derive_nonce(NONCE_A, 2) == 0x543b8fd26b186431ull);
    boot(0, NONCE_A, true);
    HAL_acquisition_t a = level();
    client_t ca = client(A, 7, 800000000000ull), cb = client(B, 9, 800000100000ull);
    c_hb(&ca); c_answer(&ca, &a); step(&a); flush_out();
    CHECK(R.have_owner && addr_is(&R.owner_addr, A));
    /* an armed owner going silent: the 50 ms cut first, released only 2 s after its last
     * packet; B talks all along and never takes over while armed */
    c_cmd(&ca, HALF, 1);
    HAL_command_t c = step(&a); flush_out();
    CHECK(R.mode == RELAY_ARMED);
    const uint32_t last = R.tick - 1;
    int released_while_armed = 0, took_over = 0;
    while (R.tick - last < RELAY_RELEASE_TICKS) {
        c_hb(&cb); c_cmd(&cb, FULL, 1);
        c = step(&a); flush_out();
        released_while_armed |= !R.have_owner && R.mode == RELAY_ARMED;
        took_over |= c.motors_speed[0] == 500;
    }
    CHECK(!released_while_armed && !took_over && R.mode == RELAY_CUT);
    CHECK(R.cut_reason == RELAY_CUT_LINK_TIMEOUT && R.have_owner);   /* B's packets don't count */
    c_hb(&cb); step(&a); flush_out();
    CHECK(!R.have_owner && R.locked && R.stats.owner_releases == 1);
    CHECK(R.nonce == relay_derive_nonce(NONCE_A, 1) && R.nonce != (NONCE_A & RELAY_NONCE_MASK));
    /* the fresh challenge goes to the last authentic sender (B); the old nonce is bad */
    c_timesync(&cb, 424242, (int64_t)NONCE_A); step(&a); flush_out();
    CHECK(R.locked && R.stats.challenge_bad == 1);
    CHECK(c_answer(&cb, &a) == (int64_t)relay_derive_nonce(NONCE_A, 1));
    step(&a); flush_out();
    CHECK(!R.locked && R.have_owner && addr_is(&R.owner_addr, B) && R.owner_key[2] == 9);
    /* the latched cut survives the change of owner until the new owner's disarm */
    c_cmd(&cb, HALF, 1); c = step(&a); flush_out();
    CHECK(R.mode == RELAY_CUT && c.motors_speed[0] == 0);
    c_cmd(&cb, HALF, 0); step(&a); flush_out();
    c_cmd(&cb, HALF, 1); c = step(&a); flush_out();
    CHECK(R.mode == RELAY_ARMED && c.motors_speed[0] == 250);
    /* A now gets control reports naming B */
    c_cmd(&cb, HALF, 1); c_cmd(&ca, FULL, 1); c = step(&a);
    seen_t sa = seen_by(A); flush_out();
    CHECK(c.motors_speed[0] == 250 && sa.reports == 1 && sa.imu == 0);
    CHECK(report_names(&sa.report, 190, 255, 9, 40001) && sa.report.result == MAV_RESULT_DENIED);
    /* a disarmed owner that keeps talking (heartbeats only) is never released */
    c_cmd(&cb, HALF, 0); step(&a);
    for (int k = 0; k < 3 * (int)RELAY_RELEASE_TICKS; k++) { if (k % 100 == 0) c_hb(&cb); step(&a); flush_out(); }
    CHECK(R.have_owner && addr_is(&R.owner_addr, B) && R.stats.owner_releases == 1);
    /* silent: released again, a third nonce */
    for (int k = 0; k < (int)RELAY_RELEASE_TICKS; k++) { step(&a); flush_out(); }
    CHECK(!R.have_owner && R.locked && R.nonce == relay_derive_nonce(NONCE_A, 2));
}

static void test_owner_releases_at_once(void) {
    boot(0, NONCE_A, true);
    HAL_acquisition_t a = level();
    client_t ca = client(A, 7, 800000000000ull), cb = client(B, 9, 800000100000ull);
    c_hb(&ca); c_answer(&ca, &a); step(&a); flush_out();
    CHECK(R.have_owner && addr_is(&R.owner_addr, A));
    /* armed: a release is refused (never while the motors run) */
    c_cmd(&ca, HALF, 1); step(&a); flush_out();
    c_cmd(&ca, HALF, 1); c_release(&ca); step(&a); flush_out();
    CHECK(R.mode == RELAY_ARMED && R.have_owner && R.stats.owner_releases == 0);
    /* B's release is not the owner's: ignored */
    c_cmd(&ca, HALF, 0); c_release(&cb); step(&a); flush_out();
    CHECK(R.mode == RELAY_DISARMED && R.have_owner && R.stats.owner_releases == 0);
    /* the disarmed owner's release: free at once, re-locked with a fresh nonce */
    c_release(&ca); step(&a); flush_out();
    CHECK(!R.have_owner && R.locked && R.stats.owner_releases == 1);
    CHECK(R.stats.owner_released_by_owner == 1 && R.nonce == relay_derive_nonce(NONCE_A, 1));
    /* and the next controller answers the new challenge */
    c_hb(&cb); step(&a); flush_out();
    CHECK(c_answer(&cb, &a) == (int64_t)relay_derive_nonce(NONCE_A, 1));
    step(&a); flush_out();
    CHECK(!R.locked && R.have_owner && addr_is(&R.owner_addr, B));
}

static void test_stream_slots_never_run_out(void) {
    boot(0, NONCE_A, true);
    HAL_acquisition_t a = level();
    uint64_t now = 900000000000ull; /* wall clock of the service host, 10 us units */
    uint8_t first_answer[300]; int first_n = 0;
    /* 20 service restarts, each with a new link id (and port), each one flies, disarms and
     * goes silent; a `lab check` with its own link id in between */
    int all_flew = 1;
    for (int i = 0; i < 20; i++) {
        client_t s = client(i % 2 ? A : B, (uint8_t)(10 + i), now);
        client_t lab = client(C, (uint8_t)(100 + i), now + 50);
        c_hb(&s);
        int64_t nonce = c_answer(&s, &a);
        if (i == 0) { first_n = inq.len[(inq.tail - 1) % QN];
                      memcpy(first_answer, inq.buf[(inq.tail - 1) % QN], (size_t)first_n); }
        step(&a); flush_out();
        all_flew &= nonce != 0 && R.have_owner && addr_is(&R.owner_addr, s.who) &&
                    R.owner_key[2] == s.link;
        c_timesync(&lab, 0, 1); step(&a);
        all_flew &= seen_by(C).ts_replies == 1;              /* answered, not refused */
        flush_out();
        c_cmd(&s, HALF, 1); HAL_command_t c = step(&a);
        all_flew &= c.motors_speed[0] == 250;
        c_cmd(&s, HALF, 0); step(&a);
        for (int k = 0; k < (int)RELAY_RELEASE_TICKS; k++) { step(&a); flush_out(); }
        all_flew &= !R.have_owner && R.locked;
        now = s.ts + 100000;                                 /* a second later */
    }
    CHECK(all_flew && R.n_streams == RELAY_STREAMS);
    CHECK(R.stats.streams_evicted == 40 - RELAY_STREAMS && R.stats.owner_claims == 20);
    /* the first restart's answer, replayed: its stream was evicted long ago; refused */
    uint32_t too_old = R.stats.stream_too_old, bad = R.stats.challenge_bad;
    q_push(&inq, first_answer, first_n); step(&a); flush_out();
    CHECK(R.stats.stream_too_old == too_old + 1 && R.stats.challenge_bad == bad && R.locked);
    /* a new stream at or below the evicted floor, too (a recorded stream of this boot
     * never seen before cannot exist; anything not newer than what was evicted is refused) */
    client_t low = client(B, 200, R.evicted_floor - 1);
    c_timesync(&low, 0, 1); step(&a);
    CHECK(seen_by(B).ts_replies == 0 && R.stats.stream_too_old == too_old + 2); flush_out();
    /* the live owner's slot is never evicted: an owner flying while 30 new streams come */
    client_t s = client(A, 250, now);
    c_hb(&s); c_answer(&s, &a); step(&a); flush_out();
    CHECK(R.have_owner && R.owner_key[2] == 250);
    int ok = 1;
    for (int i = 0; i < 30; i++) {
        client_t lab = client(C, (uint8_t)(120 + i), s.ts + 10);
        c_timesync(&lab, 0, 1);
        c_cmd(&s, HALF, 1);
        HAL_command_t c = step(&a);
        ok &= c.motors_speed[0] == 250 && seen_by(C).ts_replies == 1;
        flush_out();
    }
    CHECK(ok && R.mode == RELAY_ARMED && R.stats.cmd_accepted >= 20 + 30);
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
    test_locked_at_boot_challenges();
    test_challenge_response_unlocks();
    test_bad_responses_do_not_unlock();
    test_recorded_session_replayed_after_reboot();
    test_commands_at_or_before_t0_dropped();
    test_unsigned_mode_has_no_session();
    test_owner_gets_the_stream_others_get_reports();
    test_unsigned_first_command_claims();
    test_kill_from_any_key_holder();
    test_owner_releases_at_once();
    test_release_relocks_with_a_fresh_nonce();
    test_stream_slots_never_run_out();
    printf("relay unit tests: %d checks, %d failed\n", g_checks, g_fail);
    return g_fail ? 1 : 0;
}
