/* libFuzzer target: flow dataset shards (sf_flow_shard_load_memory's validation of dtypes, shapes,
   offsets, indices, transforms and mask bit counts), then every sample read back. */
#define SHAPEFLOW_IMPLEMENTATION
#include "../../shapeflow.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_flow_shard sh;
    if (sf_flow_shard_load_memory(&ctx, data, size, "fuzz", &sh) == SF_OK) {
        size_t nv = (size_t)sh.res * sh.res * sh.res;
        float *vox = (float *)malloc(nv * sizeof(float)), *flow = (float *)malloc(3 * nv * sizeof(float)), it[5];
        int i;
        for (i = 0; i < sh.n && vox && flow; i++) sf_flow_shard_sample(&ctx, &sh, i, vox, it, flow);
        free(vox);
        free(flow);
        sf_flow_shard_free(&sh);
    }
    sf_context_release(&ctx);
    return 0;
}
