/* device.h - host simulation of the Teensy frame-sync board over the portable core.
 *
 * A state machine, no I/O of its own: the caller feeds received bytes and the current
 * device time (64-bit µs), calls kl_sim_tick() when kl_sim_next_deadline() is due, and
 * supplies a write callback for outgoing wire frames.  Behaviour (firmware/README.md):
 *   HELLO -> HELLO_REPLY, PING -> PONG, GET_STATUS -> STATUS,
 *   START -> TRIGGER packets on the schedule (plus synthetic IMU samples at imu_multiple
 *            times the frame rate, FSYNC set on the first sample at or after each rise),
 *   STOP  -> STATUS with totals; bad frames / arguments -> ERROR.
 * Fault injection (kl_sim_faults_t) models a lossy / stalling link for host tests.
 */
#ifndef KL_SIM_DEVICE_H
#define KL_SIM_DEVICE_H

#include <stddef.h>
#include <stdint.h>

#include "protocol.h"
#include "trigger_schedule.h"

#define KL_SIM_FIRMWARE_VERSION 1u
#define KL_SIM_MAX_IMU_MULTIPLE 100u
#define KL_SIM_START_LEAD_US 2000u /* first rising edge this long after START arrives */

/* Write one complete wire frame; return 0 on success, nonzero when it was not sent
 * (counted in STATUS.tx_dropped). */
typedef int (*kl_sim_write_fn)(void *ctx, const uint8_t *frame, size_t n);

typedef struct {
    uint32_t drop_every;    /* skip every Nth TRIGGER (still counted as sent); 0 = off */
    uint32_t corrupt_every; /* flip a byte in every Nth transmitted frame; 0 = off */
    uint32_t stall_after;   /* send nothing more after N triggers (0 = off) */
} kl_sim_faults_t;

typedef struct {
    kl_sim_write_fn write;
    void *ctx;
    kl_sim_faults_t faults;
    uint32_t imu_multiple; /* IMU samples per frame period; 0 = no IMU */

    kl_seq_t seq;
    kl_rx_t rx;
    uint8_t state; /* KL_STATE_* */
    kl_schedule_t sched;
    uint32_t frames_requested, triggers_sent, imu_samples, fsync_marks, tx_dropped;
    uint64_t imu_next;  /* index of the next IMU sample */
    int fsync_pending;  /* a rising edge happened since the last IMU sample */
    uint32_t frames_tx; /* frames handed to write() (for corrupt_every) */
    int stalled;
} kl_sim_device_t;

/* faults may be NULL (no faults).  imu_multiple is clamped to KL_SIM_MAX_IMU_MULTIPLE. */
void kl_sim_init(kl_sim_device_t *d, kl_sim_write_fn write, void *ctx,
                 const kl_sim_faults_t *faults, uint32_t imu_multiple);

/* Feed received bytes; complete commands are handled at device time now_us. */
void kl_sim_feed(kl_sim_device_t *d, const uint8_t *buf, size_t n, uint64_t now_us);

/* Emit every TRIGGER / IMU packet due at or before now_us. */
void kl_sim_tick(kl_sim_device_t *d, uint64_t now_us);

/* Device time of the next scheduled event, or UINT64_MAX when nothing is scheduled. */
uint64_t kl_sim_next_deadline(const kl_sim_device_t *d);

#endif
