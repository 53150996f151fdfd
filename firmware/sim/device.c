/* device.c - see device.h. */
#include "device.h"

#include <string.h>

#include "cobs.h"
#include "requests.h"

#define KL_MILLIHZ_US 1000000000ull

void kl_sim_init(kl_sim_device_t *d, kl_sim_write_fn write, void *ctx,
                 const kl_sim_faults_t *faults, uint32_t imu_multiple)
{
    memset(d, 0, sizeof *d);
    d->write = write;
    d->ctx = ctx;
    if (faults != 0) {
        d->faults = *faults;
    }
    d->imu_multiple = imu_multiple > KL_SIM_MAX_IMU_MULTIPLE ? KL_SIM_MAX_IMU_MULTIPLE
                                                             : imu_multiple;
    kl_seq_init(&d->seq);
    kl_rx_init(&d->rx);
    d->state = KL_STATE_IDLE;
}

/* Build, optionally corrupt, COBS-frame and write one packet.  drop: take a sequence
 * number but do not transmit (a packet lost on the link). */
static void send_packet(kl_sim_device_t *d, kl_packet_t *pkt, uint64_t now_us, int drop)
{
    uint8_t raw[KL_MAX_RAW_LEN];
    uint8_t frame[KL_MAX_FRAME_LEN];
    size_t raw_len = 0, enc_len = 0;

    pkt->seq = kl_seq_take(&d->seq);
    pkt->t_us = now_us;
    if (drop || d->stalled) {
        return;
    }
    if (kl_packet_build(pkt, raw, sizeof raw, &raw_len) != KL_OK) {
        d->tx_dropped += 1u;
        return;
    }
    d->frames_tx += 1u;
    if (d->faults.corrupt_every != 0u && d->frames_tx % d->faults.corrupt_every == 0u) {
        /* A single-byte error inside the CRC-covered bytes: always a CRC failure, and the
         * COBS framing stays intact, so the host sees exactly one bad frame. */
        raw[raw_len / 2u] = (uint8_t)(raw[raw_len / 2u] ^ 0xFFu);
    }
    if (kl_cobs_encode(raw, raw_len, frame, sizeof frame - 1u, &enc_len) != KL_OK) {
        d->tx_dropped += 1u;
        return;
    }
    frame[enc_len++] = 0u;
    if (d->write(d->ctx, frame, enc_len) != 0) {
        d->tx_dropped += 1u;
    }
}

static void send_error(kl_sim_device_t *d, uint16_t code, uint32_t detail, uint64_t now_us)
{
    kl_packet_t p;
    memset(&p, 0, sizeof p);
    p.type = KL_PKT_ERROR;
    p.u.error.code = code;
    p.u.error.detail = detail;
    send_packet(d, &p, now_us, 0);
}

static void send_status(kl_sim_device_t *d, uint64_t now_us)
{
    kl_packet_t p;
    memset(&p, 0, sizeof p);
    p.type = KL_PKT_STATUS;
    p.u.status.state = d->state;
    p.u.status.frames_requested = d->frames_requested;
    p.u.status.triggers_sent = d->triggers_sent;
    p.u.status.imu_samples = d->imu_samples;
    p.u.status.fsync_marks = d->fsync_marks;
    p.u.status.tx_dropped = d->tx_dropped;
    send_packet(d, &p, now_us, 0);
}

static uint64_t imu_total(const kl_sim_device_t *d)
{
    return (uint64_t)d->frames_requested * d->imu_multiple; /* 0 with n_frames 0: unbounded */
}

static int imu_active(const kl_sim_device_t *d)
{
    if (d->imu_multiple == 0u || d->state != KL_STATE_RUNNING || d->sched.stopped) {
        return 0;
    }
    return d->frames_requested == 0u || d->imu_next < imu_total(d);
}

static uint64_t imu_deadline(const kl_sim_device_t *d)
{
    uint64_t rate = (uint64_t)d->sched.rate_millihz * d->imu_multiple;
    uint64_t q = d->imu_next / rate, r = d->imu_next % rate;
    return d->sched.start_us + q * KL_MILLIHZ_US + (r * KL_MILLIHZ_US) / rate;
}

/* ---- requests: the core's dispatch (core/requests.h) over this state machine ------------ */
static void req_send(void *ctx, kl_packet_t *pkt, uint64_t t_us)
{
    send_packet((kl_sim_device_t *)ctx, pkt, t_us, 0);
}

static void req_send_error(void *ctx, uint16_t code, uint32_t detail, uint64_t t_us)
{
    send_error((kl_sim_device_t *)ctx, code, detail, t_us);
}

static uint8_t req_state(void *ctx)
{
    return ((const kl_sim_device_t *)ctx)->state;
}

static void req_start(void *ctx, const kl_schedule_t *s, uint64_t t_us)
{
    kl_sim_device_t *d = (kl_sim_device_t *)ctx;
    (void)t_us;
    d->sched = *s; /* start_us = request + KL_SIM_START_LEAD_US */
    d->state = KL_STATE_RUNNING;
    d->frames_requested = s->n_frames;
    d->triggers_sent = 0u;
    d->imu_samples = 0u;
    d->fsync_marks = 0u;
    d->imu_next = 0u;
    d->fsync_pending = 0;
}

/* The schedule is virtual: what is due by now_us (edges and IMU samples) happens before the
 * stop, so the core's deliver() that follows finds nothing left. */
static void req_stop(void *ctx, uint64_t t_us)
{
    kl_sim_device_t *d = (kl_sim_device_t *)ctx;
    kl_sim_tick(d, t_us);
    kl_schedule_stop(&d->sched);
    d->state = KL_STATE_DONE;
}

static void req_deliver(void *ctx, uint64_t t_us)
{
    kl_sim_tick((kl_sim_device_t *)ctx, t_us);
}

static void req_send_status(void *ctx, uint64_t t_us)
{
    send_status((kl_sim_device_t *)ctx, t_us);
}

static const kl_request_ops_t k_sim_requests = {
    .firmware_version = (uint16_t)KL_SIM_FIRMWARE_VERSION,
    .board = (uint8_t)KL_BOARD_HOST,
    .start_lead_us = KL_SIM_START_LEAD_US,
    .send = req_send,
    .send_error = req_send_error,
    .state = req_state,
    .start = req_start,
    .stop = req_stop,
    .deliver = req_deliver,
    .send_status = req_send_status,
};

void kl_sim_feed(kl_sim_device_t *d, const uint8_t *buf, size_t n, uint64_t now_us)
{
    size_t i;
    kl_packet_t pkt;
    for (i = 0; i < n; i++) {
        int rc = kl_rx_feed(&d->rx, buf[i], &pkt);
        if (rc == KL_RX_NONE) {
            continue;
        }
        if (rc == KL_OK) {
            kl_request_handle(&k_sim_requests, d, &pkt, now_us);
        } else {
            send_error(d, (uint16_t)rc, 0u, now_us);
        }
    }
}

static void emit_trigger(kl_sim_device_t *d, const kl_edge_t *e)
{
    kl_packet_t p;
    int drop;
    memset(&p, 0, sizeof p);
    d->triggers_sent += 1u;
    d->fsync_pending = 1;
    drop = d->faults.drop_every != 0u && d->triggers_sent % d->faults.drop_every == 0u;
    p.type = KL_PKT_TRIGGER;
    p.u.trigger.frame_index = e->frame_index;
    p.u.trigger.edge_us = e->t_us;
    send_packet(d, &p, e->t_us, drop);
    if (d->faults.stall_after != 0u && d->triggers_sent >= d->faults.stall_after) {
        d->stalled = 1;
    }
}

static void put_be16(uint8_t *p, int16_t v)
{
    uint16_t u = (uint16_t)v;
    p[0] = (uint8_t)(u >> 8);
    p[1] = (uint8_t)(u & 0xFFu);
}

static void emit_imu(kl_sim_device_t *d, uint64_t t_us)
{
    kl_packet_t p;
    uint32_t j = (uint32_t)(d->imu_next % 400u);
    int16_t tri = (int16_t)(j < 200u ? (int32_t)j - 100 : 300 - (int32_t)j); /* -100..100 */
    uint8_t fsync = d->fsync_pending ? 1u : 0u;
    memset(&p, 0, sizeof p);
    p.type = KL_PKT_IMU;
    p.u.imu.imu_id = 0u;
    p.u.imu.fsync = fsync;
    put_be16(&p.u.imu.raw[0], tri);                    /* accel x */
    put_be16(&p.u.imu.raw[2], (int16_t)(-tri));        /* accel y */
    put_be16(&p.u.imu.raw[4], 2048);                   /* accel z: 1 g at ±16 g */
    put_be16(&p.u.imu.raw[6], (int16_t)(0x0100 | fsync)); /* temp; FSYNC in TEMP_OUT_L b0 */
    put_be16(&p.u.imu.raw[8], (int16_t)(tri * 3));     /* gyro x */
    put_be16(&p.u.imu.raw[10], 0);
    put_be16(&p.u.imu.raw[12], (int16_t)(-tri * 2));
    d->fsync_pending = 0;
    d->imu_samples += 1u;
    d->fsync_marks += fsync;
    d->imu_next += 1u;
    send_packet(d, &p, t_us, 0);
}

uint64_t kl_sim_next_deadline(const kl_sim_device_t *d)
{
    uint64_t t = UINT64_MAX, ti;
    if (d->state != KL_STATE_RUNNING) {
        return t;
    }
    t = kl_schedule_next_deadline(&d->sched);
    if (imu_active(d)) {
        ti = imu_deadline(d);
        if (ti < t) {
            t = ti;
        }
    }
    return t;
}

void kl_sim_tick(kl_sim_device_t *d, uint64_t now_us)
{
    kl_edge_t e;
    while (d->state == KL_STATE_RUNNING) {
        uint64_t te = kl_schedule_next_deadline(&d->sched);
        uint64_t ti = imu_active(d) ? imu_deadline(d) : UINT64_MAX;
        if (te <= ti && te <= now_us) { /* edges first on ties: FSYNC precedes the sample */
            if (kl_schedule_poll(&d->sched, now_us, &e) && e.kind == KL_EDGE_RISE) {
                emit_trigger(d, &e);
            }
        } else if (ti <= now_us) {
            emit_imu(d, ti);
        } else {
            break;
        }
        if (kl_schedule_done(&d->sched) && !imu_active(d)) {
            d->state = KL_STATE_DONE;
        }
    }
}
