#include "cobs.h"
#include "kl_status.h"

int kl_cobs_encode(const uint8_t *in, size_t n, uint8_t *out, size_t cap, size_t *out_len)
{
    size_t i;
    size_t code_idx = 0; /* where the current block's code byte goes */
    size_t o = 1;        /* next free output index */
    uint8_t code = 1;    /* 1 + number of data bytes in the current block */

    if (out == NULL || out_len == NULL || (in == NULL && n > 0)) {
        return KL_ERR_BAD_ARG;
    }
    if (cap < 1) {
        return KL_ERR_OVERFLOW;
    }
    for (i = 0; i < n; ++i) {
        if (code == 0xFF) { /* full block: close it, no implied zero */
            if (o >= cap) {
                return KL_ERR_OVERFLOW;
            }
            out[code_idx] = code;
            code_idx = o++;
            code = 1;
        }
        if (in[i] == 0) {
            if (o >= cap) {
                return KL_ERR_OVERFLOW;
            }
            out[code_idx] = code;
            code_idx = o++;
            code = 1;
        } else {
            if (o >= cap) {
                return KL_ERR_OVERFLOW;
            }
            out[o++] = in[i];
            ++code;
        }
    }
    out[code_idx] = code;
    *out_len = o;
    return KL_OK;
}

int kl_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap, size_t *out_len)
{
    size_t i = 0;
    size_t o = 0;

    if (out_len == NULL || (in == NULL && n > 0) || (out == NULL && cap > 0)) {
        return KL_ERR_BAD_ARG;
    }
    if (n == 0) {
        return KL_ERR_COBS;
    }
    while (i < n) {
        uint8_t code = in[i++];
        uint8_t j;
        if (code == 0) {
            return KL_ERR_COBS;
        }
        for (j = 1; j < code; ++j) {
            uint8_t b;
            if (i >= n) {
                return KL_ERR_COBS;
            }
            b = in[i++];
            if (b == 0) {
                return KL_ERR_COBS;
            }
            if (o >= cap) {
                return KL_ERR_OVERFLOW;
            }
            out[o++] = b;
        }
        if (code != 0xFF && i < n) {
            if (o >= cap) {
                return KL_ERR_OVERFLOW;
            }
            out[o++] = 0;
        }
    }
    *out_len = o;
    return KL_OK;
}
