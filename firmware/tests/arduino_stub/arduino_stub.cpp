/* arduino_stub.cpp - host definitions for Arduino.h / SPI.h (stand-in, see Arduino.h). */
#include "Arduino.h"
#include "SPI.h"

#include <string.h>

static uint64_t g_now;
static uint8_t g_pin[256], g_mode[256];
void (*stub_on_pin_write)(uint8_t, uint8_t);

uint64_t stub_now(void) { return g_now; }
void stub_set_now(uint64_t t) { g_now = t; }
uint32_t micros(void) { return (uint32_t)g_now; }
uint32_t millis(void) { return (uint32_t)(g_now / 1000u); }
void delay(uint32_t ms) { g_now += (uint64_t)ms * 1000u; }
void delayMicroseconds(uint32_t us) { g_now += us; }
void pinMode(uint8_t pin, uint8_t mode) { g_mode[pin] = mode; }
void digitalWrite(uint8_t pin, uint8_t value) { digitalWriteFast(pin, value); }
void digitalWriteFast(uint8_t pin, uint8_t value)
{
    g_pin[pin] = value ? 1u : 0u;
    if (stub_on_pin_write != 0) {
        stub_on_pin_write(pin, g_pin[pin]);
    }
}
uint8_t stub_pin(uint8_t pin) { return g_pin[pin]; }
uint8_t stub_pin_mode(uint8_t pin) { return g_mode[pin]; }

/* ---- IntervalTimer: registry of constructed timers (zero-initialised storage) ---- */
static IntervalTimer *g_timers[16];
static int g_ntimers;

IntervalTimer::IntervalTimer() : funct_(0), period_(0), due_(0), active_(false), prio_(128)
{
    if (g_ntimers < 16) {
        g_timers[g_ntimers++] = this;
    }
}

bool IntervalTimer::start(void (*funct)(), double us)
{
    if (funct == 0 || !(us > 0.0)) {
        return false;
    }
    funct_ = funct;
    period_ = us;
    due_ = (double)g_now + us;
    active_ = true;
    return true;
}

void IntervalTimer::end() { active_ = false; }

void IntervalTimer::stub_fire()
{
    due_ += period_; /* reload before the callback: it may end() or begin() again */
    funct_();
}

double stub_next_timer_due(void)
{
    double best = 1e300;
    for (int i = 0; i < g_ntimers; i++) {
        if (g_timers[i]->stub_active() && g_timers[i]->stub_due() < best) {
            best = g_timers[i]->stub_due();
        }
    }
    return best;
}

void stub_run_due_timers(void)
{
    for (;;) {
        IntervalTimer *t = 0;
        for (int i = 0; i < g_ntimers; i++) {
            IntervalTimer *c = g_timers[i];
            if (c->stub_active() && (uint64_t)c->stub_due() <= g_now &&
                (t == 0 || c->stub_due() < t->stub_due())) {
                t = c;
            }
        }
        if (t == 0) {
            return;
        }
        uint64_t saved = g_now;
        g_now = (uint64_t)t->stub_due(); /* zero interrupt latency: micros() reads the due µs */
        t->stub_fire();
        g_now = saved;
    }
}

/* ---- Serial ---- */
usb_serial_class Serial;
static uint8_t g_in[65536], g_out[1 << 20];
static size_t g_in_r, g_in_w, g_out_n;
static int g_room = 4096;

void stub_serial_push(const uint8_t *buf, size_t n)
{
    for (size_t i = 0; i < n && g_in_w < sizeof g_in; i++) {
        g_in[g_in_w++] = buf[i];
    }
}
size_t stub_serial_take(uint8_t *buf, size_t cap)
{
    size_t n = g_out_n < cap ? g_out_n : cap;
    memcpy(buf, g_out, n);
    memmove(g_out, g_out + n, g_out_n - n);
    g_out_n -= n;
    return n;
}
void stub_set_write_room(int n) { g_room = n; }
int usb_serial_class::available() { return (int)(g_in_w - g_in_r); }
int usb_serial_class::read() { return g_in_r < g_in_w ? g_in[g_in_r++] : -1; }
int usb_serial_class::availableForWrite() { return g_room; }
size_t usb_serial_class::write(const uint8_t *buf, size_t n)
{
    size_t k = 0;
    while (k < n && g_out_n < sizeof g_out) {
        g_out[g_out_n++] = buf[k++];
    }
    return k;
}

/* ---- SPI ---- */
SPIClass SPI;
uint8_t (*stub_spi_device)(uint8_t, const SPISettings &);
static SPISettings g_spi;
static int g_in_txn;
void SPIClass::begin() {}
void SPIClass::beginTransaction(SPISettings s) { g_spi = s; g_in_txn = 1; }
void SPIClass::endTransaction() { g_in_txn = 0; }
uint8_t SPIClass::transfer(uint8_t data)
{
    if (!g_in_txn || stub_spi_device == 0) {
        return 0xFFu;
    }
    return stub_spi_device(data, g_spi);
}
