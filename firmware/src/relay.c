/*
 * spider-hil onboard relay: see relay.h. MAVLink C headers are generated at build time by
 * pymavlink's mavgen from its common.xml (firmware/Makefile); nothing is vendored.
 *
 * Channels: MAVLINK_COMM_0 encodes what we send (signed when cfg.signing), MAVLINK_COMM_1
 * parses what we receive with the library's own signing check OFF: we verify signatures
 * ourselves, first and in constant time, and only an authentic packet may advance its
 * stream's timestamp (so a forged far-future timestamp cannot lock the service out).
 *
 * Session (signed mode): see relay.h and docs/relay-session.md. Locked from init until an
 * authentic TIMESYNC response echoes this boot's nonce; commands only from that stream,
 * with signature timestamps above the response's.
 *
 * Control authority: the core, not the port, decides where each datagram goes. Every
 * received datagram comes with its source address (relay_recv_fn); the owner is (address,
 * stream); replies (TIMESYNC, control reports, kill ACKs) go to the sender, the sensor
 * stream to the owner (while free: to the last authentic sender). Order within a tick:
 * receive (claims, commands, kills), release check, decide (motors), send sensors.
 */
#include <math.h>
#include <string.h>

#include "common/mavlink.h"

#include "relay.h"

#define CH_TX MAVLINK_COMM_0
#define CH_RX MAVLINK_COMM_1
#define TICKS_PER_S 200u
#define G_MPS2 9.81f

relay_t g_relay;
static mavlink_signing_t s_tx_signing;

void RSEDU_control(HAL_acquisition_t *acq, HAL_command_t *cmd) { relay_step(&g_relay, acq, cmd); }

void relay_default_config(relay_config_t *cfg)
{
    memset(cfg, 0, sizeof(*cfg));
    cfg->system_id = 1;
    cfg->component_id = MAV_COMP_ID_AUTOPILOT1;
    cfg->signing = true;
    cfg->link_id = 1;
    cfg->cmd_timeout_ticks = 10;          /* 50 ms */
    cfg->max_flight_ticks = 20u * TICKS_PER_S;
    cfg->max_tilt_arm_rad = 0.17453293f;  /* 10 deg */
    cfg->max_horiz_acc_mps2 = 6.0f;
    cfg->horiz_acc_ticks = 4;
    cfg->omega_sq_per_cmd = 13840.8f;
    cfg->omega_sq_max = 13840.8f * (float)RELAY_MOTOR_MAX;
}

void relay_init(relay_t *r, const relay_config_t *cfg)
{
    memset(r, 0, sizeof(*r));
    r->cfg = *cfg;
    r->mode = RELAY_DISARMED;
    memset(&s_tx_signing, 0, sizeof(s_tx_signing));
    memcpy(s_tx_signing.secret_key, cfg->key, 32);
    s_tx_signing.link_id = cfg->link_id;
    s_tx_signing.flags = cfg->signing ? MAVLINK_SIGNING_FLAG_SIGN_OUTGOING : 0;
    mavlink_status_t *tx = mavlink_get_channel_status(CH_TX);
    memset(tx, 0, sizeof(*tx));
    tx->signing = cfg->signing ? &s_tx_signing : NULL;
    mavlink_status_t *rx = mavlink_get_channel_status(CH_RX);
    memset(rx, 0, sizeof(*rx));
    rx->signing = NULL;
    r->nonce = cfg->boot_nonce & RELAY_NONCE_MASK;
    r->locked = cfg->signing; /* no key, nothing to prove: unsigned has no session */
}

uint8_t relay_status_port(const relay_t *r)
{
    return (uint8_t)((uint32_t)r->mode | ((uint32_t)(r->cut_reason & 0x0Fu) << 2) |
                     (r->locked ? RELAY_STATUS_LOCKED : 0u) |
                     ((r->cut_reason & RELAY_CUT_KILL) ? RELAY_STATUS_KILL : 0u));
}

static uint32_t status_custom_mode(const relay_t *r)
{
    return (uint32_t)r->mode | (r->locked ? RELAY_STATUS_LOCKED : 0u) |
           ((uint32_t)r->cut_reason << 8);
}

int16_t relay_motor_cmd(const relay_config_t *cfg, float control)
{
    if (!(control > 0.0f)) return 0; /* also NaN */
    float c = control * cfg->omega_sq_max / cfg->omega_sq_per_cmd;
    if (c >= (float)RELAY_MOTOR_MAX) return RELAY_MOTOR_MAX;
    return (int16_t)lroundf(c);
}

/* ------------------------------------------------------------------ signing */

int relay_signature_ok(const uint8_t key[32], const uint8_t *frame, size_t len)
{
    if (len < MAVLINK_NUM_NON_PAYLOAD_BYTES + MAVLINK_SIGNATURE_BLOCK_LEN) return 0;
    mavlink_sha256_ctx ctx;
    uint8_t sig[6];
    mavlink_sha256_init(&ctx);
    mavlink_sha256_update(&ctx, key, 32);
    mavlink_sha256_update(&ctx, frame, (uint32_t)(len - 6));
    mavlink_sha256_final_48(&ctx, sig);
    uint8_t diff = 0;
    for (int i = 0; i < 6; i++) diff |= (uint8_t)(sig[i] ^ frame[len - 6 + i]);
    return diff == 0;
}

static uint64_t sig_timestamp(const mavlink_message_t *msg)
{
    uint64_t ts = 0;
    for (int i = 5; i >= 0; i--) ts = (ts << 8) | msg->signature[1 + i];
    return ts;
}

static bool same_stream(const uint8_t key[3], const mavlink_message_t *msg)
{
    return key[0] == msg->sysid && key[1] == msg->compid && key[2] == msg->signature[0];
}

/* Our own (sysid, compid): a packet we sent, sent back. The key is the same both ways, so
 * it verifies; answering it, or taking our reply to our own reflected challenge as the
 * response, would let anyone on the link unlock the session. */
static int own_packet(relay_t *r, const mavlink_message_t *msg)
{
    if (msg->sysid != r->cfg.system_id || msg->compid != r->cfg.component_id) return 0;
    r->stats.own_dropped++;
    return 1;
}

uint64_t relay_derive_nonce(uint64_t boot, uint32_t k)
{
    uint8_t in[12];
    for (int i = 0; i < 8; i++) in[i] = (uint8_t)(boot >> (56 - 8 * i));
    for (int i = 0; i < 4; i++) in[8 + i] = (uint8_t)(k >> (24 - 8 * i));
    mavlink_sha256_ctx ctx;
    uint8_t first48[6];
    mavlink_sha256_init(&ctx);
    mavlink_sha256_update(&ctx, in, sizeof(in));
    mavlink_sha256_final_48(&ctx, first48);
    /* final_48 leaves the whole digest in the state words: take its first 8 bytes */
    const uint64_t h = ((uint64_t)ctx.counter[0] << 32) | ctx.counter[1];
    return h & RELAY_NONCE_MASK;
}

static uint8_t msg_link(const mavlink_message_t *msg)
{
    return (msg->incompat_flags & MAVLINK_IFLAG_SIGNED) ? msg->signature[0] : 0;
}

/* The slot to reuse when all are taken: the least recently used one that is not the
 * owner's stream (-1: none, only possible with RELAY_STREAMS == 1). */
static int lru_victim(const relay_t *r)
{
    int best = -1;
    uint32_t best_age = 0;
    for (int k = 0; k < r->n_streams; k++) {
        if (r->have_owner && memcmp(r->rx_sign_key[k], r->owner_key, 3) == 0) continue;
        const uint32_t age = r->tick - r->rx_sign_tick[k];
        if (best < 0 || age > best_age) {
            best = k;
            best_age = age;
        }
    }
    return best;
}

/* 1: authentic, fresh and not our own; 0: dropped (counted). */
static int accept_signed(relay_t *r, const mavlink_message_t *msg)
{
    const bool signed_pkt = (msg->incompat_flags & MAVLINK_IFLAG_SIGNED) != 0;
    if (!r->cfg.signing) return 1; /* unsigned: as ever, anyone may send anything */
    if (!signed_pkt) {
        r->stats.unsigned_dropped++;
        return 0;
    }
    uint8_t buf[MAVLINK_MAX_PACKET_LEN];
    uint16_t n = mavlink_msg_to_send_buffer(buf, msg);
    if (!relay_signature_ok(r->cfg.key, buf, n)) {
        r->stats.bad_signature++;
        return 0;
    }
    if (own_packet(r, msg)) return 0; /* before the stream table: takes no stream slot */
    const uint64_t ts = sig_timestamp(msg);
    const uint8_t link = msg->signature[0];
    int k;
    for (k = 0; k < r->n_streams; k++)
        if (same_stream(r->rx_sign_key[k], msg)) break;
    if (k < r->n_streams) {
        if (ts <= r->rx_sign_ts[k]) {
            r->stats.replayed++;
            return 0;
        }
    } else {
        /* a new stream: above every evicted stream's newest timestamp (their replays stay
         * refused), and at most 60 s older than the newest authentic one (the signing
         * spec's rule, against our only clock: what key holders sent) */
        if (ts <= r->evicted_floor || ts + RELAY_NEW_STREAM_MAX_AGE < r->rx_newest_ts) {
            r->stats.stream_too_old++;
            r->stats.replayed++;
            return 0;
        }
        if (r->n_streams >= RELAY_STREAMS) {
            k = lru_victim(r);
            if (k < 0) {
                r->stats.replayed++;
                return 0;
            }
            if (r->rx_sign_ts[k] > r->evicted_floor) r->evicted_floor = r->rx_sign_ts[k];
            r->stats.streams_evicted++;
        } else {
            k = r->n_streams++;
        }
        r->rx_sign_key[k][0] = msg->sysid;
        r->rx_sign_key[k][1] = msg->compid;
        r->rx_sign_key[k][2] = link;
    }
    r->rx_sign_ts[k] = ts;
    r->rx_sign_tick[k] = r->tick;
    if (ts > r->rx_newest_ts) r->rx_newest_ts = ts;
    /* we have no clock: our own timestamps follow the newest authentic one */
    if (ts > r->tx_sign_ts) r->tx_sign_ts = ts;
    return 1;
}

/* ------------------------------------------------------------------ authority */

static bool addr_eq(const relay_addr_t *a, const relay_addr_t *b)
{
    return a->len == b->len && memcmp(a->bytes, b->bytes, a->len) == 0;
}

/* Is this packet (from this address) the owner's? */
static bool from_owner(const relay_t *r, const mavlink_message_t *msg, const relay_addr_t *from)
{
    return r->have_owner && addr_eq(from, &r->owner_addr) && r->owner_key[0] == msg->sysid &&
           r->owner_key[1] == msg->compid && r->owner_key[2] == msg_link(msg);
}

static void claim(relay_t *r, const mavlink_message_t *msg, const relay_addr_t *from)
{
    r->have_owner = true;
    r->owner_addr = *from;
    r->owner_key[0] = msg->sysid;
    r->owner_key[1] = msg->compid;
    r->owner_key[2] = msg_link(msg);
    r->owner_tick = r->tick;
    r->have_cmd = false; /* an earlier owner's command times mean nothing to this one */
    r->stats.owner_claims++;
}

/* Disarmed (or cut) and silent for RELAY_RELEASE_TICKS: free again. Signed, re-lock with a
 * fresh nonce (a new session: the service sees a new run); unsigned, just forget. */
static void release(relay_t *r);

static void check_release(relay_t *r)
{
    if (!r->have_owner || r->mode == RELAY_ARMED) return;
    if (r->tick - r->owner_tick < RELAY_RELEASE_TICKS) return;
    release(r);
}

/* Free the relay now (the owner's silence, or its own release command). */
static void release(relay_t *r)
{
    r->have_owner = false;
    memset(&r->owner_addr, 0, sizeof(r->owner_addr));
    memset(r->owner_key, 0, sizeof(r->owner_key));
    r->have_cmd = false;
    r->stats.owner_releases++;
    if (!r->cfg.signing) return;
    r->locked = true;
    r->session_ts = 0;
    memset(r->session_key, 0, sizeof(r->session_key));
    /* a fresh nonce without new entropy: never 0, never this boot's earlier ones (a
     * 63-bit hash; the loop guards the last one and the boot nonce explicitly) */
    uint64_t n;
    do {
        n = relay_derive_nonce(r->cfg.boot_nonce, ++r->releases);
    } while (n == 0 || n == r->nonce || n == (r->cfg.boot_nonce & RELAY_NONCE_MASK));
    r->nonce = n;
}

/* ------------------------------------------------------------------ receive */

static void send_datagram(relay_t *r, const relay_addr_t *to, const uint8_t *buf, size_t n);

static size_t put(relay_t *r, mavlink_message_t *msg, uint8_t *dg, size_t used)
{
    (void)r;
    uint16_t n = mavlink_msg_to_send_buffer(dg + used, msg);
    return used + n;
}

static bool report_allowed(relay_t *r)
{
    if (r->have_report && r->tick - r->report_tick < RELAY_REPORT_TICKS) {
        r->stats.reports_suppressed++;
        return false;
    }
    r->have_report = true;
    r->report_tick = r->tick;
    return true;
}

static void pack_heartbeat(relay_t *r, mavlink_message_t *m)
{
    uint8_t base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED |
                   (r->mode == RELAY_ARMED ? MAV_MODE_FLAG_SAFETY_ARMED : 0);
    mavlink_msg_heartbeat_pack_chan(r->cfg.system_id, r->cfg.component_id, CH_TX, m,
                                    MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_GENERIC, base,
                                    status_custom_mode(r),
                                    r->mode == RELAY_CUT ? MAV_STATE_CRITICAL : MAV_STATE_ACTIVE);
}

/* A controller that is not the owner spoke: tell it who is (spider_link.control.
 * control_report), with our HEARTBEAT first when it sent one. At most one report per
 * RELAY_REPORT_TICKS in all (a spoofed source address cannot make us an amplifier). */
static void send_control_report(relay_t *r, const mavlink_message_t *msg,
                                const relay_addr_t *to, bool with_heartbeat)
{
    if (!report_allowed(r)) return;
    uint8_t dg[2 * MAVLINK_MAX_PACKET_LEN];
    size_t used = 0;
    mavlink_message_t m;
    s_tx_signing.timestamp = r->tx_sign_ts + 1;
    if (with_heartbeat) {
        pack_heartbeat(r, &m);
        used = put(r, &m, dg, used);
    }
    const uint32_t packed = (uint32_t)r->owner_key[0] | ((uint32_t)r->owner_key[2] << 8) |
                            ((uint32_t)r->owner_addr.port << 16);
    int32_t param2;
    memcpy(&param2, &packed, sizeof(param2)); /* the same bits, as an int32 */
    mavlink_msg_command_ack_pack_chan(r->cfg.system_id, r->cfg.component_id, CH_TX, &m,
                                      RELAY_CONTROL_REPORT_COMMAND,
                                      r->mode == RELAY_ARMED ? MAV_RESULT_DENIED
                                                             : MAV_RESULT_TEMPORARILY_REJECTED,
                                      r->owner_key[1], param2, msg->sysid, msg->compid);
    used = put(r, &m, dg, used);
    r->tx_sign_ts = s_tx_signing.timestamp;
    send_datagram(r, to, dg, used);
    r->stats.control_reports++;
}

static void cut(relay_t *r, uint8_t reason)
{
    r->mode = RELAY_CUT;
    r->cut_reason |= reason;
    r->cmd_since_cut = false; /* only a disarmed command after this clears it */
}

/* The kill, from any key holder (owner or not): cut now, latched; ACK to the sender. */
static void on_kill(relay_t *r, const mavlink_message_t *msg, const relay_addr_t *from)
{
    /* signed: newer than this boot's newest session T0 — a kill recorded before the
     * session opened (in an earlier boot: a stream this boot never saw) never acts */
    if (r->cfg.signing && sig_timestamp(msg) <= r->kill_floor) {
        r->stats.kill_refused++;
        return;
    }
    cut(r, RELAY_CUT_KILL);
    r->stats.kills++;
    uint8_t dg[MAVLINK_MAX_PACKET_LEN];
    mavlink_message_t m;
    s_tx_signing.timestamp = r->tx_sign_ts + 1;
    mavlink_msg_command_ack_pack_chan(r->cfg.system_id, r->cfg.component_id, CH_TX, &m,
                                      RELAY_KILL_COMMAND, MAV_RESULT_ACCEPTED, 0, 0,
                                      msg->sysid, msg->compid);
    size_t used = put(r, &m, dg, 0);
    r->tx_sign_ts = s_tx_signing.timestamp;
    send_datagram(r, from, dg, used);
}

/* An authentic TIMESYNC response (tc1 != 0): does it answer the current challenge? */
static void on_challenge_response(relay_t *r, const mavlink_message_t *msg, int64_t ts1,
                                  const relay_addr_t *from)
{
    if (!r->cfg.signing) return; /* no session without a key */
    if (r->nonce == 0 || (uint64_t)ts1 != r->nonce) {
        r->stats.challenge_bad++; /* an earlier boot's (or session's) nonce, or garbage */
        return;
    }
    if (!r->locked) return;      /* a late answer to a second challenge: already up */
    r->locked = false;
    r->session_ts = sig_timestamp(msg);
    if (r->session_ts > r->kill_floor) r->kill_floor = r->session_ts;
    r->session_key[0] = msg->sysid;
    r->session_key[1] = msg->compid;
    r->session_key[2] = msg->signature[0];
    r->session_tick = r->tick;
    claim(r, msg, from);         /* the session's stream, at this address, is the owner */
}

static void on_command(relay_t *r, const mavlink_message_t *msg, const relay_addr_t *from)
{
    if (r->cfg.signing && r->locked) {
        r->stats.cmd_locked++;
        return;
    }
    if (r->have_owner && !from_owner(r, msg, from)) {
        r->stats.cmd_not_owner++; /* never reaches the motors */
        send_control_report(r, msg, from, false);
        return;
    }
    mavlink_hil_actuator_controls_t c;
    mavlink_msg_hil_actuator_controls_decode(msg, &c);
    for (int i = 0; i < 4; i++) {
        if (!isfinite(c.controls[i]) || c.controls[i] < 0.0f || c.controls[i] > 1.0f) {
            r->stats.cmd_invalid++;
            return;
        }
    }
    if (!r->have_owner) {
        if (r->cfg.signing) { /* signed and unlocked implies an owner: never here */
            r->stats.cmd_locked++;
            return;
        }
        claim(r, msg, from); /* unsigned: the first valid command of a free relay */
    }
    if (r->cfg.signing && sig_timestamp(msg) <= r->session_ts) {
        r->stats.cmd_outside_session++;
        return;
    }
    if (r->have_cmd && c.time_usec < r->last_cmd_time_usec) {
        r->stats.cmd_stale++;
        return;
    }
    memcpy(r->controls, c.controls, sizeof(r->controls));
    r->cmd_armed = (c.mode & MAV_MODE_FLAG_SAFETY_ARMED) != 0;
    r->last_cmd_time_usec = c.time_usec;
    r->last_cmd_tick = r->tick;
    r->have_cmd = true;
    r->cmd_since_cut = true;
    r->stats.cmd_accepted++;
}

static void on_message(relay_t *r, const mavlink_message_t *msg, const relay_addr_t *from)
{
    if (msg->msgid == MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS) {
        on_command(r, msg, from);
    } else if (msg->msgid == MAVLINK_MSG_ID_HEARTBEAT) {
        if (r->have_owner && !from_owner(r, msg, from)) send_control_report(r, msg, from, true);
    } else if (msg->msgid == MAVLINK_MSG_ID_COMMAND_LONG) {
        mavlink_command_long_t cl;
        mavlink_msg_command_long_decode(msg, &cl);
        if (cl.command == RELAY_KILL_COMMAND && cl.param1 == 0.0f && cl.param2 == RELAY_KILL_MAGIC)
            on_kill(r, msg, from);
        else if (cl.command == RELAY_RELEASE_COMMAND && from_owner(r, msg, from) &&
                 r->mode != RELAY_ARMED) {
            /* the owner gives the vehicle up (a service that stops cleanly): free at once,
             * as after 2 s of its silence; never while the motors run */
            release(r);
            r->stats.owner_released_by_owner++;
        }
    } else if (msg->msgid == MAVLINK_MSG_ID_TIMESYNC) {
        mavlink_timesync_t ts;
        mavlink_msg_timesync_decode(msg, &ts);
        if (ts.tc1 == 0) { /* a request (anyone's): answered to its sender, our clock in ns */
            mavlink_message_t out;
            uint8_t buf[MAVLINK_MAX_PACKET_LEN];
            /* tc1 != 0: a reply must never look like a request (tick 0 would give 0) */
            int64_t now_ns = (int64_t)r->tick * RELAY_TICK_US * 1000;
            s_tx_signing.timestamp = ++r->tx_sign_ts;
            mavlink_msg_timesync_pack_chan(r->cfg.system_id, r->cfg.component_id, CH_TX, &out,
                                           now_ns > 0 ? now_ns : 1, ts.ts1);
            r->tx_sign_ts = s_tx_signing.timestamp;
            send_datagram(r, from, buf, put(r, &out, buf, 0));
            r->stats.timesync_replies++;
        } else { /* a response: to our challenge? */
            on_challenge_response(r, msg, ts.ts1, from);
        }
    }
}

static void receive_all(relay_t *r)
{
    uint8_t dg[RELAY_MAX_DATAGRAM];
    for (int n_dg = 0; n_dg < 32 && r->cfg.recv; n_dg++) {
        relay_addr_t from;
        memset(&from, 0, sizeof(from));
        int n = r->cfg.recv(r->cfg.io_ctx, &from, dg, sizeof(dg));
        if (n <= 0) break;
        if (from.len > RELAY_ADDR_MAX) from.len = RELAY_ADDR_MAX; /* a port bug: stay in bounds */
        r->stats.rx_datagrams++;
        mavlink_status_t st;
        mavlink_message_t msg;
        mavlink_status_t *rx = mavlink_get_channel_status(CH_RX);
        uint16_t drops_before = rx->packet_rx_drop_count;
        for (int i = 0; i < n; i++) {
            if (mavlink_parse_char(CH_RX, dg[i], &msg, &st) == MAVLINK_FRAMING_OK) {
                if (accept_signed(r, &msg)) {
                    r->stats.rx_packets++;
                    r->last_src = from; /* while free, the stream goes here */
                    r->have_last_src = true;
                    if (from_owner(r, &msg, &from)) r->owner_tick = r->tick;
                    on_message(r, &msg, &from);
                }
            }
        }
        r->stats.parse_errors += (uint16_t)(rx->packet_rx_drop_count - drops_before);
        /* a datagram is self-contained: forget a truncated tail */
        mavlink_reset_channel_status(CH_RX);
    }
}

/* ------------------------------------------------------------------ safety */

static float tilt_rad(const HAL_acquisition_t *a)
{
    float ax = a->accel_mps2[0], ay = a->accel_mps2[1], az = a->accel_mps2[2];
    float n = sqrtf(ax * ax + ay * ay + az * az);
    if (!(n > 0.5f * G_MPS2 && n < 1.5f * G_MPS2)) return 3.14159265f; /* not at rest */
    float c = -az / n;
    if (c > 1.0f) c = 1.0f;
    if (c < -1.0f) c = -1.0f;
    return acosf(c);
}

static void decide(relay_t *r, const HAL_acquisition_t *acq, HAL_command_t *out)
{
    const bool fresh = !r->locked && r->have_cmd &&
                       (r->tick - r->last_cmd_tick) <= r->cfg.cmd_timeout_ticks;
    switch (r->mode) {
    case RELAY_DISARMED:
        if (fresh && r->cmd_armed) {
            if (tilt_rad(acq) > r->cfg.max_tilt_arm_rad) {
                cut(r, RELAY_CUT_NOT_LEVEL);
            } else {
                r->mode = RELAY_ARMED;
                r->armed_since_tick = r->tick;
            }
        }
        break;
    case RELAY_ARMED:
        if (!fresh) {
            cut(r, RELAY_CUT_LINK_TIMEOUT);
        } else if (!r->cmd_armed) {
            r->mode = RELAY_DISARMED;
        } else if (r->tick - r->armed_since_tick > r->cfg.max_flight_ticks) {
            cut(r, RELAY_CUT_MAX_FLIGHT_TIME);
        } else if (r->cfg.max_horiz_acc_mps2 > 0.0f &&
                   hypotf(acq->accel_mps2[0], acq->accel_mps2[1]) > r->cfg.max_horiz_acc_mps2) {
            /* persistent, not a one-sample impact spike (touchdown, a bump) */
            if (++r->horiz_acc_count >= r->cfg.horiz_acc_ticks) cut(r, RELAY_CUT_HORIZ_ACC);
        } else {
            r->horiz_acc_count = 0;
        }
        break;
    case RELAY_CUT: /* latched until a fresh disarmed command received after the cut */
        if (fresh && !r->cmd_armed && r->cmd_since_cut) {
            r->mode = RELAY_DISARMED;
            r->cut_reason = 0;
        }
        break;
    }
    for (int i = 0; i < 4; i++) {
        out->motors_speed[i] = (r->mode == RELAY_ARMED) ? relay_motor_cmd(&r->cfg, r->controls[i]) : 0;
        r->motors[i] = out->motors_speed[i];
    }
}

/* ------------------------------------------------------------------ send */

static void send_datagram(relay_t *r, const relay_addr_t *to, const uint8_t *buf, size_t n)
{
    if (!r->cfg.send || n == 0 || to == NULL) return;
    if (r->cfg.send(r->cfg.io_ctx, to, buf, n) < 0) r->stats.tx_errors++;
    else r->stats.tx_datagrams++;
}

static void send_sensors(relay_t *r, const HAL_acquisition_t *a)
{
    uint8_t dg[RELAY_MAX_DATAGRAM];
    size_t used = 0;
    mavlink_message_t m;
    const uint8_t sys = r->cfg.system_id, comp = r->cfg.component_id;
    const uint64_t t_us = (uint64_t)r->tick * RELAY_TICK_US;
    s_tx_signing.timestamp = r->tx_sign_ts + 1;

    /* flow and gyro integrate between flow samples (OPTICAL_FLOW_RAD is integrated) */
    const float dt = RELAY_TICK_US * 1e-6f;
    r->flow_int[0] += a->flow_radps[0] * dt;
    r->flow_int[1] += a->flow_radps[1] * dt;
    for (int i = 0; i < 3; i++) r->gyro_int[i] += a->gyro_radps[i] * dt;
    r->flow_ticks++;

    const uint32_t custom = status_custom_mode(r);
    if (r->tick % TICKS_PER_S == 0 || custom != r->reported_custom) {
        /* 1 Hz, and at once on a change of mode, cut reasons or locked */
        pack_heartbeat(r, &m);
        used = put(r, &m, dg, used);
        r->reported_custom = custom;
    }
    if (r->tick % TICKS_PER_S == 0) {
        uint16_t mv = (a->battery_v > 0.0f && a->battery_v < 60.0f)
                          ? (uint16_t)lroundf(a->battery_v * 1000.0f) : UINT16_MAX;
        mavlink_msg_sys_status_pack_chan(sys, comp, CH_TX, &m, 0, 0, 0, 0, mv, -1, -1,
                                         0, (uint16_t)(r->stats.bad_signature + r->stats.unsigned_dropped),
                                         0, 0, 0, 0, 0, 0, 0);
        used = put(r, &m, dg, used);
    }
    const uint8_t status = relay_status_port(r);
    if (r->tick % 10u == 0 || status != r->reported_status) {
        /* the motor command as applied (0..500); mode, cut reasons and locked in `port` */
        mavlink_msg_servo_output_raw_pack_chan(sys, comp, CH_TX, &m, (uint32_t)t_us, status,
                                               (uint16_t)r->motors[0], (uint16_t)r->motors[1],
                                               (uint16_t)r->motors[2], (uint16_t)r->motors[3],
                                               0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0);
        used = put(r, &m, dg, used);
        r->reported_status = status;
    }
    if (a->imu_samples > 0) {
        mavlink_msg_highres_imu_pack_chan(sys, comp, CH_TX, &m, t_us, a->accel_mps2[0],
                                          a->accel_mps2[1], a->accel_mps2[2], a->gyro_radps[0],
                                          a->gyro_radps[1], a->gyro_radps[2], 0, 0, 0, 0, 0,
                                          a->pressure_alt_m, 0, 0x083F, 0);
        used = put(r, &m, dg, used);
    }
    if (a->sonar_new) {
        float cm = a->sonar_m * 100.0f;
        uint16_t cur = (cm > 0.0f && cm < 65535.0f) ? (uint16_t)lroundf(cm) : 0;
        uint8_t quality = (cur >= 20 && cur <= 400) ? 100 : 1;
        float q[4] = {0, 0, 0, 0};
        mavlink_msg_distance_sensor_pack_chan(sys, comp, CH_TX, &m, (uint32_t)(t_us / 1000u), 20, 400,
                                              cur, MAV_DISTANCE_SENSOR_ULTRASOUND, 0,
                                              MAV_SENSOR_ROTATION_PITCH_270, 50, 0, 0, q, quality);
        used = put(r, &m, dg, used);
    }
    if (a->flow_new) {
        uint32_t integ_us = r->flow_ticks * RELAY_TICK_US;
        mavlink_msg_optical_flow_rad_pack_chan(sys, comp, CH_TX, &m, t_us, 0, integ_us,
                                               r->flow_int[0], r->flow_int[1], r->gyro_int[0],
                                               r->gyro_int[1], r->gyro_int[2], 0, a->flow_quality,
                                               0, a->sonar_m);
        used = put(r, &m, dg, used);
        r->flow_int[0] = r->flow_int[1] = 0.0f;
        r->gyro_int[0] = r->gyro_int[1] = r->gyro_int[2] = 0.0f;
        r->flow_ticks = 0;
    }
    if (r->locked && r->nonce != 0 && r->tick % RELAY_CHALLENGE_TICKS == 0) {
        /* the session challenge: a TIMESYNC request carrying this boot's nonce */
        mavlink_msg_timesync_pack_chan(sys, comp, CH_TX, &m, 0, (int64_t)r->nonce);
        used = put(r, &m, dg, used);
        r->stats.challenge_sent++;
    }
    r->tx_sign_ts = s_tx_signing.timestamp;
    /* the owner's address only; while free, the last authentic sender's (none yet: none) */
    send_datagram(r, r->have_owner ? &r->owner_addr : (r->have_last_src ? &r->last_src : NULL),
                  dg, used);
}

void relay_step(relay_t *r, const HAL_acquisition_t *acq, HAL_command_t *cmd)
{
    receive_all(r);
    check_release(r);
    decide(r, acq, cmd);
    send_sensors(r, acq);
    r->tick++;
    r->tx_sign_ts += RELAY_TICK_US / 10u; /* signing time runs in 10 us units */
}
