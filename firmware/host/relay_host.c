/*
 * Host build of the onboard relay: the relay core of src/relay.c over POSIX UDP, driven by
 * its own 5 ms clock, with a stub HAL (a level drone at rest: what the real hook sees on
 * the bench). Lets the service, `spider-hil lab check` and the tests talk to the real C
 * relay on loopback. Never point it at anything but loopback on a machine without the
 * drone.
 *
 *   relay_host --listen 127.0.0.1:PORT (--key HEX64 | --unsigned) [--duration S]
 *              [--max-flight S] [--tilt-deg D] [--battery-v V]
 *
 * Replies go to the address of the last datagram that held an authentic packet. On exit
 * (SIGINT/SIGTERM or --duration) it prints one JSON line of statistics to stdout.
 */
#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "relay.h"

typedef struct {
    int fd;
    struct sockaddr_in last_src, peer;
    int have_peer;
} io_t;

static volatile sig_atomic_t g_stop = 0;
static void on_signal(int s) { (void)s; g_stop = 1; }

static int io_send(void *ctx, const uint8_t *buf, size_t len)
{
    io_t *io = ctx;
    if (!io->have_peer) return 0;
    ssize_t n = sendto(io->fd, buf, len, 0, (struct sockaddr *)&io->peer, sizeof(io->peer));
    return n < 0 ? -1 : (int)n;
}

static int io_recv(void *ctx, uint8_t *buf, size_t cap)
{
    io_t *io = ctx;
    socklen_t sl = sizeof(io->last_src);
    ssize_t n = recvfrom(io->fd, buf, cap, MSG_DONTWAIT, (struct sockaddr *)&io->last_src, &sl);
    if (n < 0) return (errno == EAGAIN || errno == EWOULDBLOCK) ? 0 : -1;
    return (int)n;
}

static void io_authentic(void *ctx)
{
    io_t *io = ctx;
    io->peer = io->last_src;
    io->have_peer = 1;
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

static void usage(void)
{
    fprintf(stderr, "usage: relay_host --listen HOST:PORT (--key HEX64 | --unsigned) "
                    "[--duration S] [--max-flight S] [--tilt-deg D] [--battery-v V]\n");
    exit(2);
}

int main(int argc, char **argv)
{
    const char *listen = NULL, *key_hex = NULL;
    int unsigned_ok = 0;
    double duration_s = 0, max_flight_s = 20.0, tilt_deg = 0.0, battery_v = 3.9;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = (i + 1 < argc) ? argv[i + 1] : NULL;
        if (!strcmp(a, "--listen") && v) { listen = v; i++; }
        else if (!strcmp(a, "--key") && v) { key_hex = v; i++; }
        else if (!strcmp(a, "--unsigned")) unsigned_ok = 1;
        else if (!strcmp(a, "--duration") && v) { duration_s = atof(v); i++; }
        else if (!strcmp(a, "--max-flight") && v) { max_flight_s = atof(v); i++; }
        else if (!strcmp(a, "--tilt-deg") && v) { tilt_deg = atof(v); i++; }
        else if (!strcmp(a, "--battery-v") && v) { battery_v = atof(v); i++; }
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
    cfg.on_authentic = io_authentic;
    cfg.io_ctx = &io;
    relay_init(&g_relay, &cfg);

    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    fprintf(stderr, "relay_host: listening on %s (%s)\n", listen, cfg.signing ? "signed" : "UNSIGNED");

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

    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    const long period_ns = (long)RELAY_TICK_US * 1000L;
    uint64_t max_ticks = duration_s > 0 ? (uint64_t)(duration_s * 200.0) : UINT64_MAX;
    for (uint64_t k = 0; k < max_ticks && !g_stop; k++) {
        acq.sonar_new = 1;
        acq.flow_new = ((k * 60u) / 200u) != (((k + 1) * 60u) / 200u);
        RSEDU_control(&acq, &cmd);
        next.tv_nsec += period_ns;
        while (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec++; }
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL) == EINTR && !g_stop) {}
    }
    const relay_stats_t *s = &g_relay.stats;
    printf("{\"ticks\": %u, \"mode\": %d, \"cut_reason\": %u, \"rx_datagrams\": %u, "
           "\"rx_packets\": %u, \"unsigned_dropped\": %u, \"bad_signature\": %u, "
           "\"replayed\": %u, \"parse_errors\": %u, \"cmd_accepted\": %u, \"cmd_invalid\": %u, "
           "\"cmd_stale\": %u, \"tx_datagrams\": %u, \"timesync_replies\": %u}\n",
           g_relay.tick, (int)g_relay.mode, g_relay.cut_reason, s->rx_datagrams, s->rx_packets,
           s->unsigned_dropped, s->bad_signature, s->replayed, s->parse_errors, s->cmd_accepted,
           s->cmd_invalid, s->cmd_stale, s->tx_datagrams, s->timesync_replies);
    fflush(stdout);
    close(io.fd);
    return 0;
}
