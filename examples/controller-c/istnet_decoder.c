/* istnet serial pose protocol v1 decoder: see istnet_decoder.h. */
#include "istnet_decoder.h"

uint16_t istnet_crc16(const uint8_t *data, size_t len)
{
    /* CRC-16/IBM-3740: poly 0x1021, init 0xFFFF, no reflection, no xorout */
    uint16_t crc = 0xFFFF;
    size_t i;
    int bit;
    for (i = 0; i < len; i++) {
        crc ^= (uint16_t)(data[i] << 8);
        for (bit = 0; bit < 8; bit++)
            crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
    return crc;
}

void istnet_decoder_init(struct istnet_decoder *d)
{
    d->len = 0;
    d->overflow = 0;
}

static uint16_t u16le(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

static uint32_t u32le(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* Decodes COBS in place; returns the decoded length or -1. */
static long cobs_decode(uint8_t *buf, size_t len)
{
    size_t r = 0, w = 0, k;
    while (r < len) {
        size_t code = buf[r];
        if (code == 0 || r + code > len)
            return -1;
        r++;
        for (k = 1; k < code; k++) {
            if (buf[r] == 0)
                return -1;
            buf[w++] = buf[r++];
        }
        if (code != 0xFF && r < len)
            buf[w++] = 0;
    }
    return (long)w;
}

static enum istnet_result parse(const uint8_t *p, size_t n, struct istnet_message *m)
{
    const uint8_t *b = p + 12;
    size_t body = n - 12;
    int i;
    if (p[0] != ISTNET_VERSION)
        return ISTNET_ERR_VERSION;
    m->type = p[1];
    m->sequence = u16le(p + 2);
    m->timestamp_us = (uint64_t)u32le(p + 4) | ((uint64_t)u32le(p + 8) << 32);
    switch (p[1]) {
    case ISTNET_POSE:
        if (body < 32)
            return ISTNET_ERR_TRUNCATED;
        m->u.pose.object_id = u16le(b);
        m->u.pose.category = b[2];
        m->u.pose.flags = b[3];
        for (i = 0; i < 4; i++)
            m->u.pose.quaternion[i] = (int16_t)u16le(b + 4 + 2 * i);
        for (i = 0; i < 3; i++)
            m->u.pose.translation_um[i] = (int32_t)u32le(b + 12 + 4 * i);
        for (i = 0; i < 3; i++)
            m->u.pose.size_100um[i] = u16le(b + 24 + 2 * i);
        m->u.pose.confidence = u16le(b + 30);
        return ISTNET_OK;
    case ISTNET_END_OF_FRAME:
        if (body < 5)
            return ISTNET_ERR_TRUNCATED;
        m->u.end_of_frame.frame_sequence = u32le(b);
        m->u.end_of_frame.objects = b[4];
        return ISTNET_OK;
    case ISTNET_STATUS:
        if (body < 20)
            return ISTNET_ERR_TRUNCATED;
        m->u.status.uptime_ms = u32le(b);
        m->u.status.frames = u32le(b + 4);
        m->u.status.dropped_frames = u32le(b + 8);
        m->u.status.dropped_messages = u32le(b + 12);
        m->u.status.errors = u32le(b + 16);
        return ISTNET_OK;
    default:
        return ISTNET_UNKNOWN;
    }
}

enum istnet_result istnet_decoder_push(struct istnet_decoder *d, uint8_t byte,
                                       struct istnet_message *out)
{
    long n;
    size_t len;
    if (byte != 0) {
        if (d->len < sizeof d->buf)
            d->buf[d->len++] = byte;
        else
            d->overflow = 1;
        return ISTNET_NONE;
    }
    len = d->len;
    d->len = 0;
    if (d->overflow) {
        d->overflow = 0;
        return ISTNET_ERR_OVERSIZED;
    }
    if (len == 0)
        return ISTNET_NONE;
    n = cobs_decode(d->buf, len);
    if (n < 0)
        return ISTNET_ERR_FRAMING;
    if (n < 14)
        return ISTNET_ERR_SHORT;
    if (istnet_crc16(d->buf, (size_t)n - 2) != u16le(d->buf + n - 2))
        return ISTNET_ERR_CRC;
    return parse(d->buf, (size_t)n - 2, out);
}
