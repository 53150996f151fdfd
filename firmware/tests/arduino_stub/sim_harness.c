/* sim_harness.c - the host simulator (sim/device.c) behind harness.cpp's command language,
 * so tests can send one request script to both and compare replies (sketch <-> simulator).
 *   clock <u64> | setup | rx <hex> | run <us> | flush   (room / pins are accepted, ignored)
 * argv[1]: IMU samples per frame period (default 0). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "device.h"

static uint8_t g_out[1u << 20];
static size_t g_out_n;

static int write_cb(void *ctx, const uint8_t *frame, size_t n)
{
    (void)ctx;
    if (g_out_n + n > sizeof g_out) {
        return 1;
    }
    memcpy(g_out + g_out_n, frame, n);
    g_out_n += n;
    return 0;
}

int main(int argc, char **argv)
{
    static char line[1u << 16];
    static uint8_t buf[1u << 15];
    kl_sim_device_t d;
    uint64_t now = 0;
    kl_sim_init(&d, write_cb, NULL, NULL, argc > 1 ? (uint32_t)strtoul(argv[1], NULL, 0) : 0u);
    while (fgets(line, sizeof line, stdin) != NULL) {
        char cmd[16] = {0};
        const char *arg;
        if (sscanf(line, "%15s", cmd) != 1) {
            continue;
        }
        arg = line + strlen(cmd);
        while (*arg == ' ') {
            arg++;
        }
        if (!strcmp(cmd, "clock")) {
            now = strtoull(arg, NULL, 0);
        } else if (!strcmp(cmd, "rx")) {
            size_t n = 0;
            unsigned v;
            while (arg[0] && arg[1] && n < sizeof buf && sscanf(arg, "%2x", &v) == 1) {
                buf[n++] = (uint8_t)v;
                arg += 2;
            }
            kl_sim_feed(&d, buf, n, now);
        } else if (!strcmp(cmd, "run")) {
            uint64_t end = now + strtoull(arg, NULL, 0);
            for (; now <= end; now++) {
                if (kl_sim_next_deadline(&d) <= now) {
                    kl_sim_tick(&d, now);
                }
            }
            now = end;
        } else if (!strcmp(cmd, "flush")) {
            size_t i;
            printf("tx ");
            for (i = 0; i < g_out_n; i++) {
                printf("%02x", g_out[i]);
            }
            printf("\n");
            g_out_n = 0;
        }
        fflush(stdout);
    }
    return 0;
}
