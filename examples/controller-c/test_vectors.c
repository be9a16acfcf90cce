/*
 * Checks the C decoder against the test vectors of docs/PROTOCOL.md, a
 * stream with garbage and corrupted frames, and, if given, a captured
 * stream file (each message printed as one line).
 *
 *   gcc -std=c99 -Wall -Wextra -Werror -pedantic -O2 \
 *       istnet_decoder.c test_vectors.c -o test_vectors
 *   ./test_vectors [STREAM_FILE]
 */
#include <stdio.h>
#include <string.h>

#include "istnet_decoder.h"

static int failures = 0;

#define CHECK(cond)                                                        \
    do {                                                                   \
        if (!(cond)) {                                                     \
            fprintf(stderr, "%s:%d: check failed: %s\n", __FILE__,         \
                    __LINE__, #cond);                                      \
            failures++;                                                    \
        }                                                                  \
    } while (0)

static const uint8_t POSE[] = {
    0x04, 0x01, 0x01, 0x01, 0x04, 0x40, 0x42, 0x0f, 0x01, 0x01, 0x01, 0x01,
    0x02, 0x07, 0x05, 0x05, 0x02, 0x82, 0x5a, 0x01, 0x03, 0x82, 0x5a, 0x01,
    0x04, 0xa0, 0x86, 0x01, 0x05, 0xb0, 0x3c, 0xff, 0xff, 0x03, 0x35, 0x0c,
    0x0b, 0x20, 0x03, 0xe8, 0x03, 0x84, 0x03, 0x66, 0xe6, 0x14, 0x89, 0x00};
static const uint8_t END_OF_FRAME[] = {
    0x04, 0x01, 0x02, 0x02, 0x04, 0x40, 0x42, 0x0f, 0x01, 0x01, 0x01,
    0x01, 0x02, 0x2a, 0x01, 0x01, 0x04, 0x01, 0xcc, 0x8e, 0x00};
static const uint8_t STATUS[] = {
    0x04, 0x01, 0x03, 0x03, 0x04, 0xa0, 0x25, 0x26, 0x01, 0x01, 0x01, 0x01,
    0x03, 0xc4, 0x09, 0x01, 0x02, 0x4b, 0x01, 0x01, 0x02, 0x03, 0x01, 0x01,
    0x02, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x03, 0x3c, 0x38, 0x00};

/* Feeds bytes; stores up to `cap` results (message or error code). */
static size_t feed(struct istnet_decoder *d, const uint8_t *bytes, size_t n,
                   int *results, struct istnet_message *msgs, size_t cap)
{
    size_t i, k = 0;
    struct istnet_message m;
    for (i = 0; i < n; i++) {
        enum istnet_result r = istnet_decoder_push(d, bytes[i], &m);
        if (r != ISTNET_NONE && k < cap) {
            results[k] = r;
            msgs[k] = m;
            k++;
        }
    }
    return k;
}

static void print_message(const struct istnet_message *m)
{
    if (m->type == ISTNET_POSE) {
        const struct istnet_pose *p = &m->u.pose;
        printf("{\"type\":\"pose\",\"seq\":%u,\"t_us\":%llu,\"id\":%u,\"category\":%u,"
               "\"flags\":%u,\"q\":[%d,%d,%d,%d],\"t_um\":[%ld,%ld,%ld],"
               "\"size_100um\":[%u,%u,%u],\"confidence\":%u}\n",
               m->sequence, (unsigned long long)m->timestamp_us, p->object_id,
               p->category, p->flags, p->quaternion[0], p->quaternion[1],
               p->quaternion[2], p->quaternion[3], (long)p->translation_um[0],
               (long)p->translation_um[1], (long)p->translation_um[2],
               p->size_100um[0], p->size_100um[1], p->size_100um[2], p->confidence);
    } else if (m->type == ISTNET_END_OF_FRAME) {
        printf("{\"type\":\"end_of_frame\",\"seq\":%u,\"t_us\":%llu,\"frame\":%lu,\"objects\":%u}\n",
               m->sequence, (unsigned long long)m->timestamp_us,
               (unsigned long)m->u.end_of_frame.frame_sequence, m->u.end_of_frame.objects);
    } else if (m->type == ISTNET_STATUS) {
        printf("{\"type\":\"status\",\"seq\":%u,\"t_us\":%llu,\"frames\":%lu}\n",
               m->sequence, (unsigned long long)m->timestamp_us,
               (unsigned long)m->u.status.frames);
    }
}

static int decode_file(const char *path)
{
    struct istnet_decoder d;
    struct istnet_message m;
    long ok = 0, bad = 0;
    int c;
    FILE *f = fopen(path, "rb");
    if (!f) {
        fprintf(stderr, "%s: cannot open\n", path);
        return 1;
    }
    istnet_decoder_init(&d);
    while ((c = fgetc(f)) != EOF) {
        enum istnet_result r = istnet_decoder_push(&d, (uint8_t)c, &m);
        if (r == ISTNET_OK) {
            print_message(&m);
            ok++;
        } else if (r < 0) {
            bad++;
        }
    }
    fclose(f);
    fprintf(stderr, "%s: %ld messages, %ld bad frames\n", path, ok, bad);
    return ok > 0 ? 0 : 1;
}

int main(int argc, char **argv)
{
    struct istnet_decoder d;
    struct istnet_message msgs[8];
    int res[8];
    size_t k;
    uint8_t stream[256];
    size_t n = 0;

    CHECK(istnet_crc16((const uint8_t *)"123456789", 9) == 0x29B1);

    istnet_decoder_init(&d);
    k = feed(&d, POSE, sizeof POSE, res, msgs, 8);
    CHECK(k == 1 && res[0] == ISTNET_OK);
    CHECK(msgs[0].type == ISTNET_POSE && msgs[0].sequence == 1);
    CHECK(msgs[0].timestamp_us == 1000000u);
    CHECK(msgs[0].u.pose.object_id == 7 && msgs[0].u.pose.category == 5);
    CHECK(msgs[0].u.pose.flags == ISTNET_FLAG_TRACKED);
    CHECK(msgs[0].u.pose.quaternion[0] == 23170 && msgs[0].u.pose.quaternion[2] == 23170);
    CHECK(msgs[0].u.pose.translation_um[0] == 100000);
    CHECK(msgs[0].u.pose.translation_um[1] == -50000);
    CHECK(msgs[0].u.pose.translation_um[2] == 800000);
    CHECK(msgs[0].u.pose.size_100um[1] == 1000 && msgs[0].u.pose.confidence == 58982);

    k = feed(&d, END_OF_FRAME, sizeof END_OF_FRAME, res, msgs, 8);
    CHECK(k == 1 && res[0] == ISTNET_OK && msgs[0].type == ISTNET_END_OF_FRAME);
    CHECK(msgs[0].u.end_of_frame.frame_sequence == 42 && msgs[0].u.end_of_frame.objects == 1);

    k = feed(&d, STATUS, sizeof STATUS, res, msgs, 8);
    CHECK(k == 1 && res[0] == ISTNET_OK && msgs[0].type == ISTNET_STATUS);
    CHECK(msgs[0].timestamp_us == 2500000u && msgs[0].u.status.frames == 75);
    CHECK(msgs[0].u.status.dropped_frames == 3 && msgs[0].u.status.dropped_messages == 1);

    /* garbage, a good pose, a corrupted end-of-frame, a good status */
    stream[n++] = 0x13;
    stream[n++] = 0x37;
    stream[n++] = 0x00;
    memcpy(stream + n, POSE, sizeof POSE);
    n += sizeof POSE;
    memcpy(stream + n, END_OF_FRAME, sizeof END_OF_FRAME);
    stream[n + 7] ^= 0x10;
    n += sizeof END_OF_FRAME;
    memcpy(stream + n, STATUS, sizeof STATUS);
    n += sizeof STATUS;
    istnet_decoder_init(&d);
    k = feed(&d, stream, n, res, msgs, 8);
    CHECK(k == 4);
    CHECK(res[0] == ISTNET_ERR_FRAMING);
    CHECK(res[1] == ISTNET_OK && msgs[1].type == ISTNET_POSE);
    CHECK(res[2] == ISTNET_ERR_CRC);
    CHECK(res[3] == ISTNET_OK && msgs[3].type == ISTNET_STATUS);

    /* an oversized frame, then the stream resumes */
    istnet_decoder_init(&d);
    memset(stream, 0x5A, sizeof stream);
    k = feed(&d, stream, sizeof stream, res, msgs, 8);
    CHECK(k == 0);
    k = feed(&d, (const uint8_t *)"\0", 1, res, msgs, 8);
    CHECK(k == 1 && res[0] == ISTNET_ERR_OVERSIZED);
    k = feed(&d, STATUS, sizeof STATUS, res, msgs, 8);
    CHECK(k == 1 && res[0] == ISTNET_OK);

    if (failures) {
        fprintf(stderr, "%d checks failed\n", failures);
        return 1;
    }
    printf("test vectors: all checks passed\n");
    if (argc > 1)
        return decode_file(argv[1]);
    return 0;
}
