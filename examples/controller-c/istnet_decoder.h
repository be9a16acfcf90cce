/*
 * istnet serial pose protocol, version 1: a streaming decoder in portable
 * C99 with no dynamic memory (docs/PROTOCOL.md). About 300 bytes of RAM
 * per decoder.
 *
 *   struct istnet_decoder d;
 *   struct istnet_message m;
 *   istnet_decoder_init(&d);
 *   for each received byte b:
 *       if (istnet_decoder_push(&d, b, &m) == ISTNET_OK) use(&m);
 */
#ifndef ISTNET_DECODER_H
#define ISTNET_DECODER_H

#include <stddef.h>
#include <stdint.h>

#define ISTNET_VERSION 1
#define ISTNET_MAX_PACKET 250
#define ISTNET_MAX_FRAME (ISTNET_MAX_PACKET + 2)

enum istnet_type {
    ISTNET_POSE = 0x01,
    ISTNET_END_OF_FRAME = 0x02,
    ISTNET_STATUS = 0x03
};

/* Outcome of istnet_decoder_push. */
enum istnet_result {
    ISTNET_NONE = 0,       /* no complete frame yet */
    ISTNET_OK = 1,         /* *out holds a message */
    ISTNET_UNKNOWN = 2,    /* valid frame of a type this decoder skips */
    ISTNET_ERR_OVERSIZED = -1,
    ISTNET_ERR_FRAMING = -2,
    ISTNET_ERR_SHORT = -3,
    ISTNET_ERR_CRC = -4,
    ISTNET_ERR_VERSION = -5,
    ISTNET_ERR_TRUNCATED = -6
};

#define ISTNET_FLAG_SYMMETRIC 0x01
#define ISTNET_FLAG_TRACKED 0x02
#define ISTNET_FLAG_GROUND_TRUTH 0x04

struct istnet_pose {
    uint16_t object_id;
    uint8_t category;      /* 0 bottle .. 5 mug */
    uint8_t flags;
    int16_t quaternion[4]; /* w, x, y, z times 32767 */
    int32_t translation_um[3];
    uint16_t size_100um[3];
    uint16_t confidence;   /* 65535 = 1 */
};

struct istnet_end_of_frame {
    uint32_t frame_sequence;
    uint8_t objects;
};

struct istnet_status {
    uint32_t uptime_ms, frames, dropped_frames, dropped_messages, errors;
};

struct istnet_message {
    uint8_t type;
    uint16_t sequence;
    uint64_t timestamp_us;
    union {
        struct istnet_pose pose;
        struct istnet_end_of_frame end_of_frame;
        struct istnet_status status;
    } u;
};

struct istnet_decoder {
    uint8_t buf[ISTNET_MAX_FRAME - 1]; /* an encoded packet, no delimiter */
    size_t len;
    int overflow;
};

void istnet_decoder_init(struct istnet_decoder *d);
enum istnet_result istnet_decoder_push(struct istnet_decoder *d, uint8_t byte,
                                       struct istnet_message *out);
uint16_t istnet_crc16(const uint8_t *data, size_t len);

#endif
