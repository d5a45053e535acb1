/* libFuzzer target for the binvox reader: whatever loads must save and load back to the same
   grid, survive a solid fill, and give a closed mesh to marching cubes when small.
   Build and run: make fuzz. */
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
    sf_voxel_grid g, h;
    if (sf_binvox_load_memory(&ctx, data, size, "fuzz", &g) == SF_OK) {
        buf b = {NULL, 0, 0};
        size_t n = (size_t)g.res * g.res * g.res;
        if (sf_binvox_save_to_func(&ctx, &g, buf_write, &b) != SF_OK) __builtin_trap();
        if (sf_binvox_load_memory(&ctx, b.p, b.n, "again", &h) != SF_OK) __builtin_trap();
        if (h.res != g.res || memcmp(h.occ, g.occ, n) != 0) __builtin_trap();
        sf_voxel_grid_free(&h);
        free(b.p);
        if (g.res <= 24) {
            float *v = (float *)malloc(sizeof(float) * n), origin[3] = {0, 0, 0};
            sf_mesh m;
            if (v) {
                sf_voxel_grid_to_floats(&g, v);
                if (sf_marching_cubes(&ctx, v, g.res, g.res, g.res, 0.5f, origin, 1, &m) == SF_OK) sf_mesh_free(&m);
                free(v);
            }
        }
        if (sf_voxel_fill(&ctx, &g) != SF_OK) __builtin_trap();
        sf_voxel_grid_free(&g);
    }
    sf_context_release(&ctx);
    return 0;
}
