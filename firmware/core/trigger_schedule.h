/* trigger_schedule.h - 64-bit µs clock from a wrapping 32-bit micros(), and the frame
 * trigger schedule (rising / falling edge times) for START(rate, pulse width, N frames).
 *
 * Edge k rises at start_us + floor(k * 1e9 / rate_millihz) µs: computed from k, never by
 * accumulating a rounded period, so there is no drift over long runs.
 */
#ifndef KL_TRIGGER_SCHEDULE_H
#define KL_TRIGGER_SCHEDULE_H

#include <stdint.h>

/* --- 32 -> 64 bit clock extension -------------------------------------------------------
 * kl_clock_extend() must be called at least once per 2^32 µs (~71.6 min) and with
 * non-decreasing true time; each call where the 32-bit value went backwards adds 2^32.
 * Not reentrant: on the MCU call it from one context (or with interrupts masked). */
typedef struct {
    uint32_t last;
    uint64_t high; /* multiple of 2^32 */
} kl_clock64_t;

void kl_clock64_init(kl_clock64_t *c, uint32_t now32);
uint64_t kl_clock_extend(kl_clock64_t *c, uint32_t now32);

/* --- trigger schedule --------------------------------------------------------------------- */
#define KL_SCHED_MAX_RATE_MILLIHZ 10000000u /* 10 kHz */

typedef enum { KL_EDGE_NONE = 0, KL_EDGE_RISE = 1, KL_EDGE_FALL = 2 } kl_edge_kind_t;

typedef struct {
    uint64_t t_us;        /* scheduled time of the edge */
    uint32_t frame_index; /* frame the edge belongs to */
    kl_edge_kind_t kind;
} kl_edge_t;

typedef struct {
    uint64_t start_us;
    uint32_t rate_millihz;
    uint32_t pulse_width_us;
    uint32_t n_frames;   /* 0 = unbounded (until STOP) */
    uint32_t next_frame; /* next frame whose edge is pending */
    int high;            /* 1 while the pulse of next_frame is high */
    int stopped;
} kl_schedule_t;

/* Validate and set up.  Returns KL_OK or KL_ERR_BAD_ARG (rate 0 or above the maximum,
 * pulse width 0, or pulse width >= the shortest period). */
int kl_schedule_init(kl_schedule_t *s, uint32_t rate_millihz, uint32_t pulse_width_us,
                     uint32_t n_frames, uint64_t start_us);

/* Offset of frame k's rising edge from start_us. */
uint64_t kl_schedule_rise_offset_us(const kl_schedule_t *s, uint64_t k);

/* Time of the next pending edge, or UINT64_MAX when the schedule is finished. */
uint64_t kl_schedule_next_deadline(const kl_schedule_t *s);

/* If the next edge is due (t_us <= now_us) consume it into *edge and return 1, else 0.
 * Call repeatedly until it returns 0 to catch up after a late wake-up. */
int kl_schedule_poll(kl_schedule_t *s, uint64_t now_us, kl_edge_t *edge);

/* Stop after the current pulse (if high, its falling edge is still delivered). */
void kl_schedule_stop(kl_schedule_t *s);

/* 1 when no edge remains. */
int kl_schedule_done(const kl_schedule_t *s);

#endif
