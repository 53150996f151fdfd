/* pty_main - serve the simulated Teensy (device.c) on a pseudo-terminal.
 *
 *   kl_pty_sim [--drop-every N] [--corrupt-every N] [--stall-after N] [--imu-multiple M]
 *
 * Prints the slave path (e.g. /dev/pts/7) as the first stdout line, then serves the device
 * on the master in real time (CLOCK_MONOTONIC, narrowed to a wrapping 32-bit micros() and
 * extended with kl_clock_extend as on the board).  Exits 0 on SIGTERM / SIGINT.
 *   --drop-every N     skip sending every Nth TRIGGER (still counted as sent)
 *   --corrupt-every N  flip a byte of every Nth transmitted frame (CRC error on the host)
 *   --stall-after N    send nothing after N triggers, but stay open
 *   --imu-multiple M   IMU samples per frame period (default 2; 0 = no IMU)
 */
#define _XOPEN_SOURCE 600

#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "device.h"

static volatile sig_atomic_t g_stop = 0;

static void on_signal(int sig)
{
    (void)sig;
    g_stop = 1;
}

static kl_clock64_t g_clock;

/* The board's micros(): 32 bits, wrapping. */
static uint32_t micros32(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint32_t)((uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u);
}

static uint64_t now_us(void)
{
    return kl_clock_extend(&g_clock, micros32());
}

static int write_all(void *ctx, const uint8_t *buf, size_t n)
{
    int fd = *(int *)ctx;
    while (n > 0) {
        ssize_t w = write(fd, buf, n);
        if (w < 0) {
            if (errno == EINTR && !g_stop) {
                continue;
            }
            return 1;
        }
        buf += (size_t)w;
        n -= (size_t)w;
    }
    return 0;
}

static int parse_u32(const char *opt, const char *s, uint32_t *out)
{
    char *end = 0;
    unsigned long v;
    if (s == 0) {
        fprintf(stderr, "kl_pty_sim: %s needs a value\n", opt);
        return -1;
    }
    errno = 0;
    v = strtoul(s, &end, 10);
    if (errno != 0 || end == s || *end != '\0' || v > 0xFFFFFFFFul || s[0] == '-') {
        fprintf(stderr, "kl_pty_sim: %s: not a non-negative integer: %s\n", opt, s);
        return -1;
    }
    *out = (uint32_t)v;
    return 0;
}

static void make_raw(int fd)
{
    struct termios t;
    if (tcgetattr(fd, &t) != 0) {
        return;
    }
    t.c_iflag &= ~(tcflag_t)(IGNBRK | BRKINT | PARMRK | ISTRIP | INLCR | IGNCR | ICRNL | IXON);
    t.c_oflag &= ~(tcflag_t)OPOST;
    t.c_lflag &= ~(tcflag_t)(ECHO | ECHONL | ICANON | ISIG | IEXTEN);
    t.c_cflag &= ~(tcflag_t)(CSIZE | PARENB);
    t.c_cflag |= (tcflag_t)CS8;
    t.c_cc[VMIN] = 1;
    t.c_cc[VTIME] = 0;
    (void)tcsetattr(fd, TCSANOW, &t);
}

int main(int argc, char **argv)
{
    kl_sim_faults_t faults;
    uint32_t imu_multiple = 2u;
    kl_sim_device_t dev;
    struct sigaction sa;
    int master, slave, i;
    const char *name;
    uint8_t buf[512];

    memset(&faults, 0, sizeof faults);
    for (i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : 0;
        uint32_t *dst;
        if (strcmp(a, "--drop-every") == 0) {
            dst = &faults.drop_every;
        } else if (strcmp(a, "--corrupt-every") == 0) {
            dst = &faults.corrupt_every;
        } else if (strcmp(a, "--stall-after") == 0) {
            dst = &faults.stall_after;
        } else if (strcmp(a, "--imu-multiple") == 0) {
            dst = &imu_multiple;
        } else {
            fprintf(stderr, "usage: kl_pty_sim [--drop-every N] [--corrupt-every N] "
                            "[--stall-after N] [--imu-multiple M]\n");
            return strcmp(a, "--help") == 0 ? 0 : 2;
        }
        if (parse_u32(a, v, dst) != 0) {
            return 2;
        }
        i++;
    }

    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal; /* no SA_RESTART: poll / write return EINTR */
    sigemptyset(&sa.sa_mask);
    sigaction(SIGTERM, &sa, 0);
    sigaction(SIGINT, &sa, 0);
    signal(SIGPIPE, SIG_IGN);

    master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) != 0 || unlockpt(master) != 0 ||
        (name = ptsname(master)) == 0) {
        perror("kl_pty_sim: pseudo-terminal");
        return 1;
    }
    /* Hold the slave open ourselves: the master then never sees a hang-up between host
     * sessions, and raw mode is set before the host opens it. */
    slave = open(name, O_RDWR | O_NOCTTY);
    if (slave < 0) {
        perror("kl_pty_sim: open slave");
        return 1;
    }
    make_raw(slave);
    printf("%s\n", name);
    fflush(stdout);

    kl_clock64_init(&g_clock, micros32());
    kl_sim_init(&dev, write_all, &master, &faults, imu_multiple);

    while (!g_stop) {
        struct pollfd pfd;
        uint64_t t = now_us();
        uint64_t next = kl_sim_next_deadline(&dev);
        int timeout_ms = 200, rc;
        if (next != UINT64_MAX) {
            uint64_t wait = next > t ? next - t : 0u;
            timeout_ms = (int)((wait + 999u) / 1000u);
            if (timeout_ms > 200) {
                timeout_ms = 200;
            }
        }
        pfd.fd = master;
        pfd.events = POLLIN;
        pfd.revents = 0;
        rc = poll(&pfd, 1, timeout_ms);
        if (rc < 0) {
            if (errno == EINTR) {
                continue;
            }
            perror("kl_pty_sim: poll");
            break;
        }
        if (rc > 0 && (pfd.revents & POLLIN)) {
            ssize_t n = read(master, buf, sizeof buf);
            if (n > 0) {
                kl_sim_feed(&dev, buf, (size_t)n, now_us());
            } else if (n < 0 && errno != EINTR && errno != EAGAIN && errno != EIO) {
                perror("kl_pty_sim: read");
                break;
            }
        }
        kl_sim_tick(&dev, now_us());
    }
    close(slave);
    close(master);
    return 0;
}
