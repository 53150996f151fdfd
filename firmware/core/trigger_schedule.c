#include "trigger_schedule.h"

#include "kl_status.h"

void kl_clock64_init(kl_clock64_t *c, uint32_t now32)
{
    c->last = now32;
    c->high = 0;
}

uint64_t kl_clock_extend(kl_clock64_t *c, uint32_t now32)
{
    if (now32 < c->last) {
        c->high += (uint64_t)1 << 32;
    }
    c->last = now32;
    return c->high | (uint64_t)now32;
}

#define KL_MILLIHZ_US 1000000000ull /* 1e6 µs/s * 1e3 mHz/Hz */

int kl_schedule_init(kl_schedule_t *s, uint32_t rate_millihz, uint32_t pulse_width_us,
                     uint32_t n_frames, uint64_t start_us)
{
    uint64_t min_period;
    if (s == 0 || rate_millihz == 0 || rate_millihz > KL_SCHED_MAX_RATE_MILLIHZ ||
        pulse_width_us == 0) {
        return KL_ERR_BAD_ARG;
    }
    min_period = KL_MILLIHZ_US / rate_millihz; /* floor: shortest gap between rises */
    if ((uint64_t)pulse_width_us >= min_period) {
        return KL_ERR_BAD_ARG;
    }
    s->start_us = start_us;
    s->rate_millihz = rate_millihz;
    s->pulse_width_us = pulse_width_us;
    s->n_frames = n_frames;
    s->next_frame = 0;
    s->high = 0;
    s->stopped = 0;
    return KL_OK;
}

uint64_t kl_schedule_rise_offset_us(const kl_schedule_t *s, uint64_t k)
{
    /* k * 1e9 overflows uint64 only past k ~ 1.8e10 (> 2^32 frames): split to be safe. */
    uint64_t q = k / s->rate_millihz;
    uint64_t r = k % s->rate_millihz;
    return q * KL_MILLIHZ_US + (r * KL_MILLIHZ_US) / s->rate_millihz;
}

int kl_schedule_done(const kl_schedule_t *s)
{
    if (s->high) {
        return 0;
    }
    if (s->stopped) {
        return 1;
    }
    return s->n_frames != 0 && s->next_frame >= s->n_frames;
}

uint64_t kl_schedule_next_deadline(const kl_schedule_t *s)
{
    uint64_t rise;
    if (kl_schedule_done(s)) {
        return UINT64_MAX;
    }
    rise = s->start_us + kl_schedule_rise_offset_us(s, s->next_frame);
    return s->high ? rise + s->pulse_width_us : rise;
}

int kl_schedule_poll(kl_schedule_t *s, uint64_t now_us, kl_edge_t *edge)
{
    uint64_t t = kl_schedule_next_deadline(s);
    if (t == UINT64_MAX || t > now_us) {
        return 0;
    }
    edge->t_us = t;
    edge->frame_index = s->next_frame;
    if (s->high) {
        edge->kind = KL_EDGE_FALL;
        s->high = 0;
        s->next_frame += 1u;
    } else {
        edge->kind = KL_EDGE_RISE;
        s->high = 1;
    }
    return 1;
}

void kl_schedule_stop(kl_schedule_t *s)
{
    s->stopped = 1;
}
