/*
 * Host build of the onboard relay: the relay core of src/relay.c over POSIX UDP, driven by
 * its own 5 ms clock, with a stub HAL (a level drone at rest: what the real hook sees on
 * the bench). Lets the service, `spider-hil lab check` and the tests talk to the real C
 * relay on loopback. Never point it at anything but loopback on a machine without the
 * drone.
 *
 *   relay_host --listen 127.0.0.1:PORT (--key HEX64 | --unsigned) [--duration S]
 *              [--max-flight S] [--tilt-deg D] [--battery-v V] [--plant HOST:PORT]
 *              [--nonce N] [--cmd-timeout-ms MS]
 *
 * With --plant the stub HAL is fed by the software plant (`spider-hil plant --profile
 * sensors`, real time, unsigned): its IMU/ultrasound/flow become HAL_acquisition_t and
 * motors_speed goes back as HIL_ACTUATOR_CONTROLS — the whole physical path but the radio.
 * Its plant socket binds 127.0.0.1:(listen port + 1) when free, so a restarted relay_host
 * is the same controller for the plant (which takes commands from its owner only).
 *
 * Signed, it starts locked (docs/relay-session.md): its per-boot nonce comes from
 * /dev/urandom, so every start of the process is a new boot with a new nonce. --nonce N
 * (decimal) fixes it instead — for tests only (0: a HAL without entropy, never unlocks).
 *
 * The port only moves datagrams: recv hands the relay core each datagram's source address
 * (IPv4 address and port, as a relay_addr_t), send takes the destination the core chose.
 * Where things go is the core's decision (relay.h, "Control authority"): the sensor stream
 * to the owner (while free, to the last authentic sender), replies to their requester.
 * On exit (SIGINT/SIGTERM or --duration) it prints one JSON line of statistics to stdout.
 */
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "common/mavlink.h"
#include "relay.h"

/* ---- optional: the HAL fed by the software plant (sensors profile, real time) -------- */
#define CH_PLANT MAVLINK_COMM_2
typedef struct {
    int fd;
    struct sockaddr_in addr;
    uint64_t newest_usec;
    uint32_t rx, tx;
} plant_t;

/* The plant side of the stub HAL binds 127.0.0.1:(listen port + 1) when it can (else any
 * port): the plant takes commands from one controller, its owner = (address, identity), so
 * a restarted relay_host (a battery swap) must come back as the same controller, as the
 * wiring between a real drone's relay and its motors does not change across a reboot. */
static int plant_open(plant_t *pl, const char *hostport, uint16_t listen_port)
{
    char host[64];
    const char *colon = strrchr(hostport, ':');
    if (!colon || (size_t)(colon - hostport) >= sizeof(host)) return -1;
    memcpy(host, hostport, (size_t)(colon - hostport));
    host[colon - hostport] = 0;
    memset(pl, 0, sizeof(*pl));
    pl->fd = socket(AF_INET, SOCK_DGRAM, 0);
    pl->addr.sin_family = AF_INET;
    pl->addr.sin_port = htons((uint16_t)atoi(colon + 1));
    if (inet_pton(AF_INET, host, &pl->addr.sin_addr) != 1) return -1;
    struct sockaddr_in any;
    memset(&any, 0, sizeof(any));
    any.sin_family = AF_INET;
    any.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (listen_port != 0 && listen_port < 65535) {
        any.sin_port = htons((uint16_t)(listen_port + 1));
        if (bind(pl->fd, (struct sockaddr *)&any, sizeof(any)) == 0) return 0;
        any.sin_port = 0; /* taken: an ephemeral port (a restart is then a new controller) */
    }
    return bind(pl->fd, (struct sockaddr *)&any, sizeof(any));
}

static void plant_send(plant_t *pl, mavlink_message_t *m)
{
    uint8_t buf[MAVLINK_MAX_PACKET_LEN];
    uint16_t n = mavlink_msg_to_send_buffer(buf, m);
    if (sendto(pl->fd, buf, n, 0, (struct sockaddr *)&pl->addr, sizeof(pl->addr)) >= 0) pl->tx++;
}

/* Newest plant sensors → the stub HAL (what the firmware would hand the hook). */
static void plant_read(plant_t *pl, HAL_acquisition_t *acq)
{
    uint8_t dg[2048];
    acq->sonar_new = 0;
    acq->flow_new = 0;
    for (;;) {
        ssize_t n = recv(pl->fd, dg, sizeof(dg), MSG_DONTWAIT);
        if (n <= 0) break;
        mavlink_message_t m;
        mavlink_status_t st;
        for (ssize_t i = 0; i < n; i++) {
            if (mavlink_parse_char(CH_PLANT, dg[i], &m, &st) != MAVLINK_FRAMING_OK) continue;
            pl->rx++;
            if (m.msgid == MAVLINK_MSG_ID_HIGHRES_IMU) {
                mavlink_highres_imu_t s;
                mavlink_msg_highres_imu_decode(&m, &s);
                if (s.time_usec < pl->newest_usec) continue;
                pl->newest_usec = s.time_usec;
                acq->accel_mps2[0] = s.xacc;
                acq->accel_mps2[1] = s.yacc;
                acq->accel_mps2[2] = s.zacc;
                acq->gyro_radps[0] = s.xgyro;
                acq->gyro_radps[1] = s.ygyro;
                acq->gyro_radps[2] = s.zgyro;
                acq->pressure_alt_m = s.pressure_alt;
                acq->imu_samples = 1;
            } else if (m.msgid == MAVLINK_MSG_ID_DISTANCE_SENSOR) {
                uint16_t cm = mavlink_msg_distance_sensor_get_current_distance(&m);
                acq->sonar_m = mavlink_msg_distance_sensor_get_signal_quality(&m) == 1 ? 0.0f : cm * 0.01f;
                acq->sonar_new = 1;
            } else if (m.msgid == MAVLINK_MSG_ID_OPTICAL_FLOW_RAD) {
                mavlink_optical_flow_rad_t f;
                mavlink_msg_optical_flow_rad_decode(&m, &f);
                float dt = f.integration_time_us * 1e-6f;
                if (dt > 0.0f) {
                    acq->flow_radps[0] = f.integrated_x / dt;
                    acq->flow_radps[1] = f.integrated_y / dt;
                }
                acq->flow_quality = f.quality;
                acq->flow_new = 1;
            }
        }
        mavlink_reset_channel_status(CH_PLANT);
    }
}

/* motors_speed (0..500) → the plant's HIL_ACTUATOR_CONTROLS (omega^2 / omega_max^2). */
static void plant_command(plant_t *pl, const HAL_command_t *cmd, const relay_config_t *cfg,
                          int heartbeat)
{
    mavlink_message_t m;
    if (heartbeat) {
        mavlink_msg_heartbeat_pack_chan(1, 190, CH_PLANT, &m, MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID,
                                        0, 0, MAV_STATE_ACTIVE);
        plant_send(pl, &m);
    }
    float c[16] = {0};
    int any = 0;
    for (int i = 0; i < 4; i++) {
        c[i] = (float)cmd->motors_speed[i] * cfg->omega_sq_per_cmd / cfg->omega_sq_max;
        any |= cmd->motors_speed[i] != 0;
    }
    mavlink_msg_hil_actuator_controls_pack_chan(1, 190, CH_PLANT, &m, pl->newest_usec, c,
                                                any ? MAV_MODE_FLAG_SAFETY_ARMED : 0, 0);
    plant_send(pl, &m);
}

typedef struct {
    int fd;
} io_t;

static volatile sig_atomic_t g_stop = 0;
static void on_signal(int s) { (void)s; g_stop = 1; }

/* relay_addr_t of the host build: the IPv4 address (4 bytes) and port (2), network order. */
static void addr_from_sockaddr(relay_addr_t *a, const struct sockaddr_in *sa)
{
    memset(a, 0, sizeof(*a));
    a->len = 6;
    memcpy(a->bytes, &sa->sin_addr.s_addr, 4);
    memcpy(a->bytes + 4, &sa->sin_port, 2);
    a->port = ntohs(sa->sin_port);
}

static int io_send(void *ctx, const relay_addr_t *to, const uint8_t *buf, size_t len)
{
    io_t *io = ctx;
    if (to->len != 6) return -1;
    struct sockaddr_in sa;
    memset(&sa, 0, sizeof(sa));
    sa.sin_family = AF_INET;
    memcpy(&sa.sin_addr.s_addr, to->bytes, 4);
    memcpy(&sa.sin_port, to->bytes + 4, 2);
    ssize_t n = sendto(io->fd, buf, len, 0, (struct sockaddr *)&sa, sizeof(sa));
    return n < 0 ? -1 : (int)n;
}

static int io_recv(void *ctx, relay_addr_t *from, uint8_t *buf, size_t cap)
{
    io_t *io = ctx;
    struct sockaddr_in src;
    for (;;) {
        socklen_t sl = sizeof(src);
        ssize_t n = recvfrom(io->fd, buf, cap, MSG_DONTWAIT, (struct sockaddr *)&src, &sl);
        if (n < 0) return (errno == EAGAIN || errno == EWOULDBLOCK) ? 0 : -1;
        if (src.sin_family != AF_INET || sl != sizeof(src)) continue; /* not IPv4: not ours */
        addr_from_sockaddr(from, &src);
        return (int)n;
    }
}

static int parse_hex_key(const char *s, uint8_t key[32])
{
    if (strlen(s) != 64) return -1;
    for (int i = 0; i < 32; i++) {
        unsigned v;
        if (sscanf(s + 2 * i, "%2x", &v) != 1) return -1;
        key[i] = (uint8_t)v;
    }
    return 0;
}

/* The host's per-boot entropy for the session nonce: 8 bytes of /dev/urandom (0 on
 * failure, which leaves the relay locked: it refuses rather than use a guessable nonce). */
static uint64_t urandom_u64(void)
{
    uint8_t b[8];
    size_t got = 0;
    int fd = open("/dev/urandom", O_RDONLY);
    while (fd >= 0 && got < sizeof(b)) {
        ssize_t n = read(fd, b + got, sizeof(b) - got);
        if (n < 0 && errno == EINTR) continue;
        if (n <= 0) break;
        got += (size_t)n;
    }
    if (fd >= 0) close(fd);
    if (got < sizeof(b)) return 0;
    uint64_t v = 0;
    for (int i = 0; i < 8; i++) v = (v << 8) | b[i];
    return v;
}

static void usage(void)
{
    fprintf(stderr, "usage: relay_host --listen HOST:PORT (--key HEX64 | --unsigned) "
                    "[--duration S] [--max-flight S] [--tilt-deg D] [--battery-v V] "
                    "[--plant HOST:PORT] [--nonce N] [--cmd-timeout-ms MS]\n");
    exit(2);
}

int main(int argc, char **argv)
{
    const char *listen = NULL, *key_hex = NULL, *plant_addr = NULL, *nonce_dec = NULL;
    int unsigned_ok = 0;
    double duration_s = 0, max_flight_s = 20.0, tilt_deg = 0.0, battery_v = 3.9;
    double cmd_timeout_ms = 0.0; /* 0: the relay's default (50 ms, as on the drone) */
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = (i + 1 < argc) ? argv[i + 1] : NULL;
        if (!strcmp(a, "--listen") && v) { listen = v; i++; }
        else if (!strcmp(a, "--key") && v) { key_hex = v; i++; }
        else if (!strcmp(a, "--unsigned")) unsigned_ok = 1;
        else if (!strcmp(a, "--plant") && v) { plant_addr = v; i++; }
        else if (!strcmp(a, "--duration") && v) { duration_s = atof(v); i++; }
        else if (!strcmp(a, "--max-flight") && v) { max_flight_s = atof(v); i++; }
        else if (!strcmp(a, "--cmd-timeout-ms") && v) { cmd_timeout_ms = atof(v); i++; }
        else if (!strcmp(a, "--tilt-deg") && v) { tilt_deg = atof(v); i++; }
        else if (!strcmp(a, "--battery-v") && v) { battery_v = atof(v); i++; }
        else if (!strcmp(a, "--nonce") && v) { nonce_dec = v; i++; }
        else usage();
    }
    if (!listen || (!key_hex && !unsigned_ok)) usage();

    relay_config_t cfg;
    relay_default_config(&cfg);
    if (key_hex) {
        if (parse_hex_key(key_hex, cfg.key) != 0) {
            fprintf(stderr, "relay_host: --key must be 64 hex characters\n");
            return 2;
        }
    } else {
        cfg.signing = false;
    }
    cfg.max_flight_ticks = (uint32_t)(max_flight_s * 200.0);
    if (cmd_timeout_ms > 0.0) /* tests on a busy host only; the drone keeps 50 ms */
        cfg.cmd_timeout_ticks = (uint16_t)(cmd_timeout_ms / 5.0 + 0.5);
    if (nonce_dec) {
        char *end = NULL;
        errno = 0;
        cfg.boot_nonce = strtoull(nonce_dec, &end, 10);
        if (errno || !end || *end || end == nonce_dec) usage();
    } else {
        cfg.boot_nonce = urandom_u64();
    }
    if (cfg.signing && (cfg.boot_nonce & RELAY_NONCE_MASK) == 0)
        fprintf(stderr, "relay_host: no boot nonce: the relay stays locked\n");

    char host[64];
    const char *colon = strrchr(listen, ':');
    if (!colon || (size_t)(colon - listen) >= sizeof(host)) usage();
    memcpy(host, listen, (size_t)(colon - listen));
    host[colon - listen] = 0;
    io_t io;
    memset(&io, 0, sizeof(io));
    io.fd = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in sa;
    memset(&sa, 0, sizeof(sa));
    sa.sin_family = AF_INET;
    sa.sin_port = htons((uint16_t)atoi(colon + 1));
    if (inet_pton(AF_INET, host, &sa.sin_addr) != 1 ||
        bind(io.fd, (struct sockaddr *)&sa, sizeof(sa)) != 0) {
        fprintf(stderr, "relay_host: cannot bind %s: %s\n", listen, strerror(errno));
        return 1;
    }
    cfg.send = io_send;
    cfg.recv = io_recv;
    cfg.io_ctx = &io;
    relay_init(&g_relay, &cfg);

    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    fprintf(stderr, "relay_host: listening on %s (%s)\n", listen,
            cfg.signing ? "signed, locked until the session challenge is answered" : "UNSIGNED");

    HAL_acquisition_t acq;
    memset(&acq, 0, sizeof(acq));
    const double tilt = tilt_deg * 3.14159265358979 / 180.0;
    acq.accel_mps2[1] = (float)(9.81 * sin(tilt));
    acq.accel_mps2[2] = (float)(-9.81 * cos(tilt));
    acq.imu_samples = 1;
    acq.battery_v = (float)battery_v;
    acq.sonar_m = 0.0f; /* on the bench: below the ultrasound's range */
    acq.flow_quality = 0;
    HAL_command_t cmd;
    memset(&cmd, 0, sizeof(cmd));
    plant_t plant;
    if (plant_addr) {
        if (plant_open(&plant, plant_addr, ntohs(sa.sin_port)) != 0) {
            fprintf(stderr, "relay_host: bad --plant %s\n", plant_addr);
            return 2;
        }
        fprintf(stderr, "relay_host: HAL fed by the plant at %s\n", plant_addr);
    }

    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    const long period_ns = (long)RELAY_TICK_US * 1000L;
    uint64_t max_ticks = duration_s > 0 ? (uint64_t)(duration_s * 200.0) : UINT64_MAX;
    for (uint64_t k = 0; k < max_ticks && !g_stop; k++) {
        if (plant_addr) {
            plant_read(&plant, &acq);
        } else {
            acq.sonar_new = 1;
            acq.flow_new = ((k * 60u) / 200u) != (((k + 1) * 60u) / 200u);
        }
        RSEDU_control(&acq, &cmd);
        if (plant_addr) plant_command(&plant, &cmd, &cfg, k % 200 == 0);
        next.tv_nsec += period_ns;
        while (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec++; }
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL) == EINTR && !g_stop) {}
    }
    const relay_stats_t *s = &g_relay.stats;
    const relay_t *g = &g_relay;
    printf("{\"ticks\": %u, \"mode\": %d, \"cut_reason\": %u, \"rx_datagrams\": %u, "
           "\"rx_packets\": %u, \"unsigned_dropped\": %u, \"bad_signature\": %u, "
           "\"replayed\": %u, \"parse_errors\": %u, \"cmd_accepted\": %u, \"cmd_invalid\": %u, "
           "\"cmd_stale\": %u, \"tx_datagrams\": %u, \"timesync_replies\": %u, "
           "\"locked\": %d, \"cmd_locked\": %u, \"cmd_outside_session\": %u, "
           "\"challenge_sent\": %u, \"challenge_bad\": %u, \"own_dropped\": %u, "
           "\"cmd_not_owner\": %u, \"control_reports\": %u, \"reports_suppressed\": %u, "
           "\"kills\": %u, \"kill_refused\": %u, \"owner_claims\": %u, "
           "\"owner_releases\": %u, \"released_by_owner\": %u, \"streams_evicted\": %u, \"stream_too_old\": %u, "
           "\"n_streams\": %u, \"owned\": %d, \"owner_system\": %u, \"owner_component\": %u, "
           "\"owner_link\": %u, \"owner_port\": %u}\n",
           g->tick, (int)g->mode, g->cut_reason, s->rx_datagrams, s->rx_packets,
           s->unsigned_dropped, s->bad_signature, s->replayed, s->parse_errors, s->cmd_accepted,
           s->cmd_invalid, s->cmd_stale, s->tx_datagrams, s->timesync_replies,
           g->locked ? 1 : 0, s->cmd_locked, s->cmd_outside_session, s->challenge_sent,
           s->challenge_bad, s->own_dropped, s->cmd_not_owner, s->control_reports,
           s->reports_suppressed, s->kills, s->kill_refused, s->owner_claims, s->owner_releases,
           s->owner_released_by_owner, s->streams_evicted, s->stream_too_old, g->n_streams, g->have_owner ? 1 : 0,
           g->owner_key[0], g->owner_key[1], g->owner_key[2], g->owner_addr.port);
    fflush(stdout);
    close(io.fd);
    return 0;
}
