/* harness.cpp - runs teensy/kinelab_sync against the Arduino stub on the host.
 *
 * stdin, one command a line:
 *   clock <u64>     set the true µs clock (micros() is its low 32 bits) - before setup
 *   setup           call setup()
 *   rx <hex>        bytes from the host into Serial
 *   run <us>        advance the clock 1 µs at a time: fire due IntervalTimers, call loop()
 *   room <n>        Serial.availableForWrite() returns n
 *   flush           print "tx <hex>" of everything the sketch wrote since the last flush
 *   pins            print "pin <p> mode <m> level <l> rises <n> width_min <a> width_max <b>"
 *                   for every pin written, and "mpu cs <p> config <hex> user_ctrl <hex>
 *                   pwr1 <hex> reads <n> fsync_reported <n>" for the fake MPU-9250
 * A fake MPU-9250 answers on SPI while pin 10 is low; FSYNC is latched on every rising edge
 * of trigger pin 2 and reported (TEMP_OUT_L bit 0) by the next data read, then cleared.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "Arduino.h"
#include "SPI.h"

void setup();
void loop();

static const uint8_t kMpuCs = 10, kFsyncPin = 2;

struct PinLog {
    unsigned rises, writes;
    uint64_t last_rise, wmin, wmax;
};
static PinLog g_log[256];

static uint8_t g_regs[128];
static int g_mpu_pos = -1; /* -1: next byte is the address */
static int g_mpu_read;
static uint8_t g_mpu_addr;
static int g_fsync_latch;
static unsigned g_mpu_reads, g_fsync_reported, g_bad_speed;

static void on_pin(uint8_t pin, uint8_t v)
{
    g_log[pin].writes++;
    if (pin == kMpuCs && v == 0) {
        g_mpu_pos = -1; /* CS falling: a new SPI transaction */
    }
}

/* Track levels separately so repeated writes of the same level are not edges. */
static uint8_t g_level[256];
static void on_pin_write(uint8_t pin, uint8_t v)
{
    on_pin(pin, v);
    PinLog &l = g_log[pin];
    if (v && !g_level[pin]) {
        l.rises++;
        l.last_rise = stub_now();
        if (pin == kFsyncPin) {
            g_fsync_latch = 1;
        }
    } else if (!v && g_level[pin] && l.rises > 0) {
        uint64_t w = stub_now() - l.last_rise;
        if (l.rises == 1 || w < l.wmin) l.wmin = w;
        if (w > l.wmax) l.wmax = w;
    }
    g_level[pin] = v;
}

static uint8_t mpu(uint8_t out, const SPISettings &s)
{
    if (stub_pin(kMpuCs) != 0) {
        return 0xFFu;
    }
    if (g_mpu_pos < 0) {
        g_mpu_read = (out & 0x80u) != 0;
        g_mpu_addr = (uint8_t)(out & 0x7Fu);
        g_mpu_pos = 0;
        if (g_mpu_read && g_mpu_addr == 0x3Bu) {
            g_mpu_reads++;
            if (s.clock_ > 20000000u) g_bad_speed++;
            /* a fresh sample: counter pattern, FSYNC in TEMP_OUT_L bit 0 */
            for (int i = 0; i < 14; i++) g_regs[0x3B + i] = (uint8_t)(g_mpu_reads + (unsigned)i);
            g_regs[0x42] = (uint8_t)((g_regs[0x42] & 0xFEu) | (g_fsync_latch ? 1u : 0u));
            g_fsync_reported += (unsigned)g_fsync_latch;
            g_fsync_latch = 0;
        } else if (!g_mpu_read && s.clock_ > 1000000u) {
            g_bad_speed++;
        }
        return 0xFFu;
    }
    uint8_t a = (uint8_t)((g_mpu_addr + g_mpu_pos++) & 0x7Fu);
    if (g_mpu_read) {
        return g_regs[a];
    }
    g_regs[a] = out;
    if (a == 0x6Bu && (out & 0x80u)) { /* reset */
        uint8_t who = g_regs[0x75];
        memset(g_regs, 0, sizeof g_regs);
        g_regs[0x75] = who;
        g_regs[0x6Bu] = 0x80u; /* remembered to show the reset happened (bit cleared below) */
    }
    return 0xFFu;
}

static void print_hex(const uint8_t *b, size_t n)
{
    for (size_t i = 0; i < n; i++) printf("%02x", b[i]);
}

int main()
{
    static uint8_t buf[1 << 20];
    char line[1 << 16];
    g_regs[0x75] = 0x71u;
    stub_on_pin_write = on_pin_write;
    stub_spi_device = mpu;
    while (fgets(line, sizeof line, stdin) != NULL) {
        char cmd[16] = {0};
        if (sscanf(line, "%15s", cmd) != 1) continue;
        const char *arg = line + strlen(cmd);
        while (*arg == ' ') arg++;
        if (!strcmp(cmd, "clock")) {
            stub_set_now(strtoull(arg, NULL, 0));
        } else if (!strcmp(cmd, "setup")) {
            setup();
        } else if (!strcmp(cmd, "rx")) {
            size_t n = 0;
            unsigned v;
            while (arg[0] && arg[1] && sscanf(arg, "%2x", &v) == 1) {
                buf[n++] = (uint8_t)v;
                arg += 2;
            }
            stub_serial_push(buf, n);
        } else if (!strcmp(cmd, "run")) {
            uint64_t end = stub_now() + strtoull(arg, NULL, 0);
            while (stub_now() < end) {
                stub_run_due_timers();
                loop();
                stub_set_now(stub_now() + 1u);
            }
            stub_run_due_timers();
            loop();
        } else if (!strcmp(cmd, "room")) {
            stub_set_write_room(atoi(arg));
        } else if (!strcmp(cmd, "flush")) {
            size_t n = stub_serial_take(buf, sizeof buf);
            printf("tx ");
            print_hex(buf, n);
            printf("\n");
        } else if (!strcmp(cmd, "pins")) {
            for (int p = 0; p < 256; p++) {
                if (g_log[p].writes == 0) continue;
                printf("pin %d mode %u level %u rises %u width_min %llu width_max %llu\n", p,
                       stub_pin_mode((uint8_t)p), stub_pin((uint8_t)p), g_log[p].rises,
                       (unsigned long long)g_log[p].wmin, (unsigned long long)g_log[p].wmax);
            }
            printf("mpu cs %u config 0x%02x user_ctrl 0x%02x pwr1 0x%02x reads %u "
                   "fsync_reported %u bad_speed %u\n", kMpuCs, g_regs[0x1A], g_regs[0x6A],
                   g_regs[0x6B], g_mpu_reads, g_fsync_reported, g_bad_speed);
        } else {
            fprintf(stderr, "unknown command %s\n", cmd);
            return 2;
        }
        fflush(stdout);
    }
    return 0;
}
