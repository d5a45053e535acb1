/* libFuzzer target for the mesh readers: built once per format (FUZZ_FORMAT = SF_MESH_OBJ,
   SF_MESH_OFF, SF_MESH_PLY, SF_MESH_XYZ, or SF_MESH_AUTO for the format detection), then the
   graph and a small patch hierarchy on whatever loads. The first byte sets the options.
   Build and run: make fuzz. */
#define SHAPEFLOW_IMPLEMENTATION
#include "../../shapeflow.h"

#ifndef FUZZ_FORMAT
#define FUZZ_FORMAT SF_MESH_AUTO
#endif

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_mesh_load_options o;
    sf_mesh m;
    if (size < 1) return 0;
    memset(&o, 0, sizeof o);
    o.format = FUZZ_FORMAT;
    o.drop_invalid_faces = data[0] & 1;
    if (sf_mesh_load_memory(&ctx, data + 1, size - 1, "fuzz", &o, &m, NULL) == SF_OK) {
        sf_graph g;
        if (sf_mesh_validate(&ctx, &m) != SF_OK) __builtin_trap();   /* a loaded mesh is always valid */
        if (m.n_vertices < 5000 && sf_mesh_graph(&ctx, &m, &g) == SF_OK) {
            sf_patch_hierarchy h;
            sf_patch_options po;
            memset(&po, 0, sizeof po);
            po.n_levels = 2; po.counts[0] = 20; po.counts[1] = 5;
            if (sf_patch_hierarchy_build(&ctx, &g, &po, &h) == SF_OK) sf_patch_hierarchy_free(&h);
            sf_graph_free(&g);
        }
        sf_mesh_free(&m);
    }
    sf_context_release(&ctx);
    return 0;
}
