/* libFuzzer target: matching model files (sf_match_model_load_memory: the safetensors container,
   the metadata (levels, widths, heads, counts, temperature, rotation, deformation, classes), every
   parameter by name and shape, the reference meshes with their face indices). */
#define SHAPEFLOW_IMPLEMENTATION
#include "../../shapeflow.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_match_model m;
    if (sf_match_model_load_memory(&ctx, data, size, "fuzz", 0, &m) == SF_OK) sf_match_model_free(&m);
    sf_context_release(&ctx);
    return 0;
}
