/* cobs.h - Consistent Overhead Byte Stuffing with explicit output bounds.
 *
 * Encoded output never contains 0x00; on the wire each frame is followed by one 0x00
 * delimiter (added by the protocol layer, not here).  A block of 254 non-zero bytes is
 * encoded with code 0xFF and no implied zero; a final 0xFF block gets no trailing code byte
 * (the variant of Cheshire & Baker's paper, matching the Wikipedia examples).
 */
#ifndef KL_COBS_H
#define KL_COBS_H

#include <stddef.h>
#include <stdint.h>

/* Worst-case encoded length (without delimiter) of n input bytes. */
#define KL_COBS_MAX_ENCODED(n) ((n) + ((n) / 254u) + 1u)

/* Encode n bytes of in into out (capacity cap).  Writes *out_len.
 * Returns KL_OK, or KL_ERR_OVERFLOW when cap is too small (nothing useful in out). */
int kl_cobs_encode(const uint8_t *in, size_t n, uint8_t *out, size_t cap, size_t *out_len);

/* Decode n encoded bytes (no delimiter) into out (capacity cap).  Writes *out_len.
 * Returns KL_OK, KL_ERR_COBS (empty input, a 0x00 inside, a code running past the end),
 * or KL_ERR_OVERFLOW.  in and out may not overlap. */
int kl_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap, size_t *out_len);

#endif
