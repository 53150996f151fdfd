/* requests.h - the device's answer to host requests (portable C99, no malloc).
 *
 * One dispatch for every implementation of the board (the host simulator sim/device.c and
 * the Teensy sketch): HELLO -> HELLO_REPLY, PING -> PONG, START (BUSY while running,
 * BAD_ARG when kl_schedule_init rejects it), STOP (NOT_RUNNING while idle, else STATUS),
 * GET_STATUS -> STATUS, any other type -> ERROR UNKNOWN_TYPE (detail = the type).  Every
 * reply is stamped with the request's device time.  What a run is (timers, virtual
 * schedule, IMU) stays with the implementation, behind kl_request_ops_t.
 */
#ifndef KL_REQUESTS_H
#define KL_REQUESTS_H

#include <stdint.h>

#include "protocol.h"
#include "trigger_schedule.h"

typedef struct {
    uint16_t firmware_version; /* HELLO_REPLY */
    uint8_t board;             /* HELLO_REPLY: KL_BOARD_* */
    uint32_t start_lead_us;    /* START: frame 0 rises this long after the request */

    /* Take a sequence number, stamp t_us and transmit *pkt. */
    void (*send)(void *ctx, kl_packet_t *pkt, uint64_t t_us);
    /* ERROR packet (code, detail). */
    void (*send_error)(void *ctx, uint16_t code, uint32_t detail, uint64_t t_us);
    /* KL_STATE_IDLE / RUNNING / DONE. */
    uint8_t (*state)(void *ctx);
    /* Begin a run from a validated schedule (start_us = request time + start_lead_us;
     * rate, pulse width and n_frames as requested); the state becomes RUNNING. */
    void (*start)(void *ctx, const kl_schedule_t *s, uint64_t t_us);
    /* End the run at t_us: no further rising edges; the state becomes DONE. */
    void (*stop)(void *ctx, uint64_t t_us);
    /* Send the TRIGGER packets (and whatever else) due at or before t_us. */
    void (*deliver)(void *ctx, uint64_t t_us);
    /* STATUS packet with the run's totals. */
    void (*send_status)(void *ctx, uint64_t t_us);
} kl_request_ops_t;

/* Answer one parsed request received at device time now_us. */
void kl_request_handle(const kl_request_ops_t *ops, void *ctx, const kl_packet_t *in,
                       uint64_t now_us);

#endif
