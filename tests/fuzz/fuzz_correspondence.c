/* libFuzzer target for correspondence files: the first byte picks the source and target sizes
   and whether -1 is allowed; whatever parses must hold indices in range, save, and parse back to
   the same map. Build and run: make fuzz. */
#define SHAPEFLOW_IMPLEMENTATION
#include "../../shapeflow.h"

typedef struct buf { unsigned char *p; size_t n, cap; } buf;
static int buf_write(void *user, const void *data, size_t size)
{
    buf *b = (buf *)user;
    if (b->n + size > b->cap) {
        unsigned char *np;
        b->cap = (b->n + size) * 2;
        np = (unsigned char *)realloc(b->p, b->cap);
        if (!np) return 1;
        b->p = np;
    }
    memcpy(b->p + b->n, data, size);
    b->n += size;
    return 0;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    int32_t a[64], b2[64];
    int ns, nt, allow, i;
    if (size < 1) return 0;
    ns = data[0] % 16; nt = 1 + (data[0] >> 4) % 8; allow = data[0] & 1;
    if (sf_correspondence_parse(&ctx, data + 1, size - 1, "fuzz", ns, nt, allow, a) == SF_OK) {
        buf b = {NULL, 0, 0};
        for (i = 0; i < ns; i++) if (a[i] < (allow ? -1 : 0) || a[i] >= nt) __builtin_trap();
        if (sf_correspondence_save_to_func(&ctx, a, ns, buf_write, &b) != SF_OK) __builtin_trap();
        if (sf_correspondence_parse(&ctx, b.p, b.n, "again", ns, nt, allow, b2) != SF_OK) __builtin_trap();
        for (i = 0; i < ns; i++) if (a[i] != b2[i]) __builtin_trap();
        free(b.p);
    } else if (!ctx.message[0]) __builtin_trap();   /* an error always says why */
    return 0;
}
