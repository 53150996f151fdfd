/* kl_status.h - status / error codes shared by the whole portable core.
 *
 * The same numbers travel in ERROR packets (payload field "code") and are mirrored by
 * acq/teensy_protocol.py (ErrorCode).  This X-macro table is the single C definition.
 */
#ifndef KL_STATUS_H
#define KL_STATUS_H

#define KL_ERROR_TABLE(X)                                                                  \
    X(OK, 0)           /* success */                                                       \
    X(SHORT, 1)        /* fewer bytes than header + crc */                                 \
    X(CRC, 2)          /* crc16 mismatch */                                                \
    X(UNKNOWN_TYPE, 3) /* packet type code not in the table */                             \
    X(BAD_LENGTH, 4)   /* payload length differs from the table */                         \
    X(COBS, 5)         /* malformed COBS frame (zero byte inside, code past the end) */     \
    X(OVERFLOW, 6)     /* output buffer / receive buffer too small */                      \
    X(BAD_ARG, 7)      /* argument out of range (e.g. START rate 0, pulse >= period) */    \
    X(BUSY, 8)         /* START while already running */                                   \
    X(NOT_RUNNING, 9)  /* STOP while idle */

enum kl_status {
#define KL_X_ENUM(name, code) KL_ERR_##name = code,
    KL_ERROR_TABLE(KL_X_ENUM)
#undef KL_X_ENUM
    KL_ERR__COUNT
};

#define KL_OK KL_ERR_OK

/* Name of a status code ("CRC", ...); "?" when unknown. */
const char *kl_status_name(int status);

#endif
