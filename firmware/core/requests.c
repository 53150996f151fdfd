#include "requests.h"

#include <string.h>

#include "kl_status.h"

static void handle_start(const kl_request_ops_t *ops, void *ctx, const kl_start_t *st,
                         uint64_t now_us)
{
    kl_schedule_t s;
    if (ops->state(ctx) == KL_STATE_RUNNING) {
        ops->send_error(ctx, KL_ERR_BUSY, KL_PKT_START, now_us);
        return;
    }
    /* rate 0 / > 10 kHz, pulse 0 / >= period -> BAD_ARG */
    if (kl_schedule_init(&s, st->rate_millihz, st->pulse_width_us, st->n_frames,
                         now_us + ops->start_lead_us) != KL_OK) {
        ops->send_error(ctx, KL_ERR_BAD_ARG, KL_PKT_START, now_us);
        return;
    }
    ops->start(ctx, &s, now_us);
}

void kl_request_handle(const kl_request_ops_t *ops, void *ctx, const kl_packet_t *in,
                       uint64_t now_us)
{
    kl_packet_t p;
    memset(&p, 0, sizeof p);
    switch (in->type) {
    case KL_PKT_HELLO:
        p.type = KL_PKT_HELLO_REPLY;
        p.u.hello_reply.protocol_version = (uint16_t)KL_PROTOCOL_VERSION;
        p.u.hello_reply.firmware_version = ops->firmware_version;
        p.u.hello_reply.board = ops->board;
        ops->send(ctx, &p, now_us);
        break;
    case KL_PKT_PING:
        p.type = KL_PKT_PONG;
        p.u.ping.token = in->u.ping.token;
        ops->send(ctx, &p, now_us);
        break;
    case KL_PKT_START:
        handle_start(ops, ctx, &in->u.start, now_us);
        break;
    case KL_PKT_STOP:
        if (ops->state(ctx) == KL_STATE_IDLE) {
            ops->send_error(ctx, KL_ERR_NOT_RUNNING, KL_PKT_STOP, now_us);
            break;
        }
        ops->stop(ctx, now_us);
        ops->deliver(ctx, now_us); /* what is already due */
        ops->send_status(ctx, now_us);
        break;
    case KL_PKT_GET_STATUS:
        ops->deliver(ctx, now_us);
        ops->send_status(ctx, now_us);
        break;
    default: /* a device -> host type sent to the device */
        ops->send_error(ctx, KL_ERR_UNKNOWN_TYPE, in->type, now_us);
        break;
    }
}
