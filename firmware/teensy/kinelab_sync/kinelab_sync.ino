/* kinelab_sync.ino - Teensy 3.6 / 4.0 / 4.1 camera trigger + MPU-9250 sketch.
 *
 * A thin shim over the portable core (firmware/core: protocol, COBS, CRC, trigger schedule
 * validation, 32->64-bit clock, MPU-9250 driver, request dispatch).  Requests are answered by
 * core/requests.c, as in the host simulator firmware/sim/device.c (same replies, errors,
 * STATUS totals): the sketch supplies the kl_request_ops_t callbacks (timers, ring buffer,
 * IMU reset); see firmware/README.md "Teensy sketch" for pins, timing and how to build it.
 *
 *   rise_timer (IntervalTimer): one shot of KL_START_LEAD_US after START (frame 0, as the
 *     simulator), then periodic at 1e9 / rate_millihz µs.
 *     ISR: raise every trigger pin, read micros() -> 64 bit, push (frame, edge_us) into a
 *     ring buffer, start fall_timer; after n_frames rises it ends itself.
 *   fall_timer (IntervalTimer, one shot of pulse_width_us, begun by the rise ISR)
 *     ISR: lower every trigger pin, end itself.
 *   loop(): USB serial bytes -> core receiver -> requests; ring buffer -> TRIGGER packets;
 *     MPU-9250 reads over SPI at KL_IMU_RATE_HZ while running -> IMU packets.
 * The device speaks only when asked: nothing is sent before a request arrives.
 */
#include <Arduino.h>
#include <SPI.h>

#include <string.h>

extern "C" {
#include "mpu9250.h"
#include "protocol.h"
#include "requests.h"
#include "trigger_schedule.h"
}

/* ---- configuration ------------------------------------------------------------------- */
#define KL_FIRMWARE_VERSION 1u
/* Camera trigger outputs (all driven together); FSYNC of every MPU-9250 is wired to the
 * trigger line.  Edit to match the wiring. */
static const uint8_t kTriggerPins[] = {2, 3};
/* One chip-select per MPU-9250 on SPI (MOSI 11, MISO 12, SCK 13); imu_id = index here. */
static const uint8_t kImuCsPins[] = {10};
#define KL_IMU_RATE_HZ 1000u          /* IMU polling rate while running (>= 2x frame rate) */
#define KL_SPI_REG_HZ 1000000u        /* MPU-9250: registers up to 1 MHz */
#define KL_SPI_DATA_HZ 20000000u      /* MPU-9250: data registers up to 20 MHz */
#define KL_RING_LEN 256u              /* rising edges buffered between ISR and loop() */
#define KL_TIMER_PRIORITY 32          /* above USB (lower number = higher priority) */
#define KL_START_LEAD_US 2000u        /* frame 0 rises this long after START (= simulator) */

#define KL_N_TRIGGER (sizeof kTriggerPins / sizeof kTriggerPins[0])
#define KL_N_IMU (sizeof kImuCsPins / sizeof kImuCsPins[0])

#if defined(ARDUINO_TEENSY41)
#define KL_BOARD KL_BOARD_TEENSY41
#elif defined(ARDUINO_TEENSY40)
#define KL_BOARD KL_BOARD_TEENSY40
#elif defined(ARDUINO_TEENSY36) || defined(__MK66FX1M0__)
#define KL_BOARD KL_BOARD_TEENSY36
#else
#define KL_BOARD KL_BOARD_HOST
#endif

/* ---- state shared with the ISRs -------------------------------------------------------- */
struct kl_ring_edge_t {
    uint32_t frame_index;
    uint64_t edge_us;
};

static IntervalTimer rise_timer, fall_timer;
static kl_clock64_t g_clock; /* ISR, or loop() with interrupts masked */
static kl_ring_edge_t g_ring[KL_RING_LEN];
static volatile uint32_t g_ring_head, g_ring_tail, g_ring_lost;
static volatile uint32_t g_rises;      /* rising edges since START = triggers_sent */
static volatile uint32_t g_rise_limit; /* n_frames; 0 = until STOP */
static volatile uint32_t g_pulse_us;
static float g_period_us;
static volatile bool g_rise_active, g_pulse_high;

/* ---- loop()-only state (mirrors kl_sim_device_t) --------------------------------------- */
struct kl_imu_port_t {
    uint8_t cs;
    bool fast; /* data reads at KL_SPI_DATA_HZ after init */
    bool ok;   /* WHO_AM_I and init succeeded at boot */
    uint8_t last_fsync;
};
static kl_imu_port_t g_imu[KL_N_IMU];
static kl_bus_t g_bus[KL_N_IMU];
static kl_seq_t g_seq;
static kl_rx_t g_rx;
static uint8_t g_state = KL_STATE_IDLE;
static uint32_t g_frames_requested, g_imu_samples, g_fsync_marks, g_tx_dropped;
static uint64_t g_imu_next_us;

static void fall_isr();

static void rise_isr()
{
    if (!g_rise_active) {
        return;
    }
    for (size_t i = 0; i < KL_N_TRIGGER; i++) {
        digitalWriteFast(kTriggerPins[i], HIGH);
    }
    uint64_t t = kl_clock_extend(&g_clock, micros());
    g_pulse_high = true;
    fall_timer.begin(fall_isr, (unsigned int)g_pulse_us);
    uint32_t k = g_rises;
    g_rises = k + 1u;
    uint32_t h = g_ring_head;
    if (h - g_ring_tail < KL_RING_LEN) {
        g_ring[h % KL_RING_LEN].frame_index = k;
        g_ring[h % KL_RING_LEN].edge_us = t;
        g_ring_head = h + 1u;
    } else {
        g_ring_lost = g_ring_lost + 1u;
    }
    if (g_rise_limit != 0u && k + 1u >= g_rise_limit) {
        g_rise_active = false;
        rise_timer.end();
    }
}

/* Frame 0: switch rise_timer from the START lead to the frame period, then rise. */
static void first_rise_isr()
{
    rise_timer.begin(rise_isr, g_period_us); /* next rise one period after this one */
    rise_isr();
}

static void fall_isr()
{
    for (size_t i = 0; i < KL_N_TRIGGER; i++) {
        digitalWriteFast(kTriggerPins[i], LOW);
    }
    g_pulse_high = false;
    fall_timer.end();
}

static uint64_t now_us()
{
    noInterrupts();
    uint64_t t = kl_clock_extend(&g_clock, micros());
    interrupts();
    return t;
}

/* ---- SPI implementation of the core's abstract MPU-9250 bus ----------------------------- */
static SPISettings spi_settings(const kl_imu_port_t *p)
{
    return SPISettings(p->fast ? KL_SPI_DATA_HZ : KL_SPI_REG_HZ, MSBFIRST, SPI_MODE3);
}

static int spi_read(void *ctx, uint8_t reg, uint8_t *buf, size_t n)
{
    kl_imu_port_t *p = static_cast<kl_imu_port_t *>(ctx);
    SPI.beginTransaction(spi_settings(p));
    digitalWriteFast(p->cs, LOW);
    SPI.transfer((uint8_t)(reg | KL_MPU_SPI_READ));
    for (size_t i = 0; i < n; i++) {
        buf[i] = SPI.transfer(0x00u);
    }
    digitalWriteFast(p->cs, HIGH);
    SPI.endTransaction();
    return 0;
}

static int spi_write(void *ctx, uint8_t reg, uint8_t value)
{
    kl_imu_port_t *p = static_cast<kl_imu_port_t *>(ctx);
    SPI.beginTransaction(spi_settings(p));
    digitalWriteFast(p->cs, LOW);
    SPI.transfer((uint8_t)(reg & 0x7Fu));
    SPI.transfer(value);
    digitalWriteFast(p->cs, HIGH);
    SPI.endTransaction();
    return 0;
}

static void bus_delay_ms(void *ctx, uint32_t ms)
{
    (void)ctx;
    delay(ms);
}

/* ---- packets out (as device.c send_packet: seq taken even when the write fails) -------- */
static void send_packet(kl_packet_t *pkt, uint64_t t_us)
{
    uint8_t frame[KL_MAX_FRAME_LEN];
    size_t len = 0;
    pkt->seq = kl_seq_take(&g_seq);
    pkt->t_us = t_us;
    if (kl_packet_encode_frame(pkt, frame, sizeof frame, &len) != KL_OK) {
        g_tx_dropped += 1u;
        return;
    }
    /* Never block (the ISR keeps triggering regardless) and never write half a frame. */
    if (Serial.availableForWrite() < (int)len || Serial.write(frame, len) != len) {
        g_tx_dropped += 1u;
    }
}

static void send_error(uint16_t code, uint32_t detail, uint64_t t_us)
{
    kl_packet_t p;
    memset(&p, 0, sizeof p);
    p.type = KL_PKT_ERROR;
    p.u.error.code = code;
    p.u.error.detail = detail;
    send_packet(&p, t_us);
}

/* Ring buffer -> TRIGGER packets (header t_us = edge time, as device.c).  Edges lost to a
 * full ring take a sequence number (the host sees the gap) and count in tx_dropped. */
static void drain_triggers()
{
    for (;;) {
        kl_ring_edge_t e = {0u, 0u};
        bool have = false;
        noInterrupts();
        uint32_t lost = g_ring_lost;
        g_ring_lost = 0u;
        uint32_t t = g_ring_tail;
        if (t != g_ring_head) {
            e = g_ring[t % KL_RING_LEN];
            g_ring_tail = t + 1u;
            have = true;
        }
        interrupts();
        for (; lost > 0u; lost--) {
            (void)kl_seq_take(&g_seq);
            g_tx_dropped += 1u;
        }
        if (!have) {
            return;
        }
        kl_packet_t p;
        memset(&p, 0, sizeof p);
        p.type = KL_PKT_TRIGGER;
        p.u.trigger.frame_index = e.frame_index;
        p.u.trigger.edge_us = e.edge_us;
        send_packet(&p, e.edge_us);
    }
}

static void send_status(uint64_t t_us)
{
    kl_packet_t p;
    memset(&p, 0, sizeof p);
    p.type = KL_PKT_STATUS;
    p.u.status.state = g_state;
    p.u.status.frames_requested = g_frames_requested;
    p.u.status.triggers_sent = g_rises;
    p.u.status.imu_samples = g_imu_samples;
    p.u.status.fsync_marks = g_fsync_marks;
    p.u.status.tx_dropped = g_tx_dropped;
    send_packet(&p, t_us);
}

static void stop_triggers()
{
    noInterrupts();
    g_rise_active = false;
    rise_timer.end(); /* a pulse already high still falls (fall_timer) */
    interrupts();
}

/* ---- requests: the core's dispatch (core/requests.h, shared with sim/device.c) ---------- */
static void req_send(void *ctx, kl_packet_t *pkt, uint64_t t_us)
{
    (void)ctx;
    send_packet(pkt, t_us);
}

static void req_send_error(void *ctx, uint16_t code, uint32_t detail, uint64_t t_us)
{
    (void)ctx;
    send_error(code, detail, t_us);
}

static uint8_t req_state(void *ctx)
{
    (void)ctx;
    return g_state;
}

/* s: validated by the core (rate 0 / > 10 kHz, pulse 0 / >= period -> BAD_ARG). */
static void req_start(void *ctx, const kl_schedule_t *s, uint64_t t_us)
{
    (void)ctx;
    g_state = KL_STATE_RUNNING;
    g_frames_requested = s->n_frames;
    g_imu_samples = 0u;
    g_fsync_marks = 0u;
    for (size_t i = 0; i < KL_N_IMU; i++) {
        g_imu[i].last_fsync = 0u;
    }
    g_imu_next_us = t_us;
    noInterrupts();
    g_ring_head = g_ring_tail = g_ring_lost = 0u;
    g_rises = 0u;
    g_rise_limit = s->n_frames;
    g_pulse_us = s->pulse_width_us;
    g_rise_active = true;
    interrupts();
    g_period_us = 1e9f / (float)s->rate_millihz;
    rise_timer.begin(first_rise_isr, (unsigned int)KL_START_LEAD_US);
}

/* Timers first, so that every edge that happened is in the ring for deliver(). */
static void req_stop(void *ctx, uint64_t t_us)
{
    (void)ctx;
    (void)t_us;
    stop_triggers();
    g_state = KL_STATE_DONE;
}

static void req_deliver(void *ctx, uint64_t t_us)
{
    (void)ctx;
    (void)t_us; /* the ring holds measured edges */
    drain_triggers();
}

static void req_send_status(void *ctx, uint64_t t_us)
{
    (void)ctx;
    send_status(t_us);
}

static const kl_request_ops_t k_requests = {
    (uint16_t)KL_FIRMWARE_VERSION, (uint8_t)KL_BOARD, KL_START_LEAD_US,
    req_send, req_send_error, req_state, req_start, req_stop, req_deliver, req_send_status,
};

static void poll_serial()
{
    kl_packet_t pkt;
    bool replied = false;
    while (Serial.available() > 0) {
        int c = Serial.read();
        if (c < 0) {
            break;
        }
        int rc = kl_rx_feed(&g_rx, (uint8_t)c, &pkt);
        if (rc == KL_RX_NONE) {
            continue;
        }
        if (rc == KL_OK) {
            kl_request_handle(&k_requests, NULL, &pkt, now_us());
        } else {
            send_error((uint16_t)rc, 0u, now_us());
        }
        replied = true;
    }
    if (replied) {
        Serial.send_now(); /* replies (PONG for clock sync) go out without batching delay */
    }
}

/* ---- IMU ------------------------------------------------------------------------------- */
static void poll_imu(uint64_t t_us)
{
    const uint64_t period = 1000000u / KL_IMU_RATE_HZ;
    if (g_state != KL_STATE_RUNNING || t_us < g_imu_next_us) {
        return;
    }
    g_imu_next_us += period;
    if (g_imu_next_us <= t_us) { /* late by more than a period: skip, do not burst */
        g_imu_next_us = t_us + period;
    }
    for (size_t i = 0; i < KL_N_IMU; i++) {
        if (!g_imu[i].ok) {
            continue;
        }
        kl_packet_t p;
        memset(&p, 0, sizeof p);
        uint64_t t_read = now_us();
        if (kl_mpu_read_data(&g_bus[i], p.u.imu.raw) != KL_MPU_OK) {
            continue;
        }
        kl_mpu_raw_t r;
        kl_mpu_unpack(p.u.imu.raw, &r); /* r.fsync: TEMP_OUT_L bit 0 (EXT_SYNC_SET = 1) */
        p.type = KL_PKT_IMU;
        p.u.imu.imu_id = (uint8_t)i;
        p.u.imu.fsync = r.fsync;
        g_imu_samples += 1u;
        if (r.fsync != 0u && g_imu[i].last_fsync == 0u) {
            g_fsync_marks += 1u; /* 0 -> 1 edges: one per trigger pulse seen by this IMU */
        }
        g_imu[i].last_fsync = r.fsync;
        send_packet(&p, t_read);
    }
}

/* ---- Arduino entry points -------------------------------------------------------------- */
void setup()
{
    for (size_t i = 0; i < KL_N_TRIGGER; i++) {
        pinMode(kTriggerPins[i], OUTPUT);
        digitalWriteFast(kTriggerPins[i], LOW);
    }
    Serial.begin(115200); /* USB: the baud rate is ignored */
    SPI.begin();
    kl_mpu_config_t cfg;
    kl_mpu_default_config(&cfg); /* 1 kHz, ±2000 dps, ±16 g, DLPF 1, FSYNC latched */
    for (size_t i = 0; i < KL_N_IMU; i++) {
        g_imu[i].cs = kImuCsPins[i];
        pinMode(kImuCsPins[i], OUTPUT);
        digitalWriteFast(kImuCsPins[i], HIGH);
    }
    for (size_t i = 0; i < KL_N_IMU; i++) {
        g_bus[i].ctx = &g_imu[i];
        g_bus[i].read = spi_read;
        g_bus[i].write = spi_write;
        g_bus[i].delay_ms = bus_delay_ms;
        g_imu[i].fast = false;
        g_imu[i].ok = kl_mpu_init(&g_bus[i], &cfg) == KL_MPU_OK &&
                      spi_write(&g_imu[i], KL_MPU_USER_CTRL, KL_MPU_USER_CTRL_I2C_IF_DIS) == 0;
        g_imu[i].fast = true;
    }
    kl_seq_init(&g_seq);
    kl_rx_init(&g_rx);
    rise_timer.priority(KL_TIMER_PRIORITY);
    fall_timer.priority(KL_TIMER_PRIORITY);
    kl_clock64_init(&g_clock, micros());
}

void loop()
{
    uint64_t t = now_us(); /* also keeps the 64-bit clock extended (>= once per 71 min) */
    poll_serial();
    drain_triggers();
    poll_imu(t);
    if (g_state == KL_STATE_RUNNING) {
        noInterrupts();
        bool finished = !g_rise_active && !g_pulse_high && g_ring_tail == g_ring_head;
        interrupts();
        if (finished) {
            g_state = KL_STATE_DONE; /* n_frames pulses out and reported */
        }
    }
}
