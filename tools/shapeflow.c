/* shapeflow: the command-line tool. Exit codes: 0 ok, 1 failed, 2 bad usage. */
#define _POSIX_C_SOURCE 199309L
#define SF_THREADS
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define EXIT_OK 0
#define EXIT_FAILED 1
#define EXIT_USAGE 2

static int usage_error(const char *fmt, const char *arg)
{
    fprintf(stderr, "shapeflow: ");
    fprintf(stderr, fmt, arg);
    fprintf(stderr, " (see --help)\n");
    return EXIT_USAGE;
}

static int is_help(const char *s) { return strcmp(s, "--help") == 0 || strcmp(s, "-h") == 0; }

/* Parses a positive integer option value; -1 on error. */
static int parse_count(const char *s)
{
    char *end;
    long v = strtol(s, &end, 10);
    if (!*s || *end || v < 1 || v > 1 << 20) return -1;
    return (int)v;
}

static void json_string(FILE *f, const char *s)
{
    fputc('"', f);
    for (; *s; s++) {
        unsigned char c = (unsigned char)*s;
        if (c == '"' || c == '\\') fprintf(f, "\\%c", c);
        else if (c < 0x20) fprintf(f, "\\u%04x", c);
        else fputc(c, f);
    }
    fputc('"', f);
}

/* ------------------------------------------------------------------------------ ckpt info */
static const char *ckpt_help =
    "usage: shapeflow ckpt info FILE [--json]\n"
    "\n"
    "Lists the tensors of a safetensors file (a shapeflow checkpoint or any other): name, dtype,\n"
    "shape and the sum of the values, then the metadata. The file is fully validated first.\n"
    "  --json   one JSON object: {\"file\", \"tensors\": [{\"name\", \"dtype\", \"shape\", \"sum\"}], \"metadata\"}\n";

static int cmd_ckpt(int argc, char **argv)
{
    const char *path = NULL;
    int json = 0, i;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0};
    sf_safetensors st;
    if (argc < 2 || is_help(argv[1])) { fputs(ckpt_help, argc < 2 ? stderr : stdout); return argc < 2 ? EXIT_USAGE : EXIT_OK; }
    if (strcmp(argv[1], "info") != 0) return usage_error("ckpt: unknown action '%s'", argv[1]);
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(ckpt_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (argv[i][0] == '-') return usage_error("ckpt info: unknown option '%s'", argv[i]);
        else if (!path) path = argv[i];
        else return usage_error("ckpt info: more than one file ('%s')", argv[i]);
    }
    if (!path) return usage_error("ckpt info: %s", "no FILE given");
    if (sf_safetensors_load_file(&ctx, path, &st) != SF_OK) {
        fprintf(stderr, "shapeflow: %s\n", ctx.message);
        return EXIT_FAILED;
    }
    if (json) printf("{\"file\":"), json_string(stdout, path), printf(",\"tensors\":[");
    else printf("%s: %d tensors, %d metadata entries\n", path, st.n_tensors, st.n_meta);
    for (i = 0; i < st.n_tensors; i++) {
        const sf_st_tensor *t = &st.tensors[i];
        float *v = (float *)malloc(sizeof(float) * (size_t)(t->numel ? t->numel : 1));
        double sum = 0;
        char shape[256];
        size_t len = 0, q;
        int d;
        if (!v) { fprintf(stderr, "shapeflow: %s: out of memory for tensor '%s'\n", path, t->name); sf_safetensors_free(&st); return EXIT_FAILED; }
        sf_safetensors_read_f32(&ctx, t, v, (size_t)t->numel);
        for (q = 0; q < t->numel; q++) sum += v[q];
        free(v);
        shape[0] = 0;
        for (d = 0; d < t->ndim && len < sizeof shape - 24; d++)
            len += (size_t)snprintf(shape + len, sizeof shape - len, d ? ",%lld" : "%lld", (long long)t->shape[d]);
        if (json) {
            printf("%s{\"name\":", i ? "," : "");
            json_string(stdout, t->name);
            printf(",\"dtype\":\"%s\",\"shape\":[%s],\"sum\":%.9g}", sf_dtype_name(t->dtype), shape, sum);
        } else {
            printf("  %-40s %-5s (%s)  sum %.9g\n", t->name, sf_dtype_name(t->dtype), shape, sum);
        }
    }
    if (json) printf("],\"metadata\":{");
    for (i = 0; i < st.n_meta; i++) {
        if (json) {
            if (i) printf(",");
            json_string(stdout, st.meta_keys[i]);
            printf(":");
            json_string(stdout, st.meta_values[i]);
        } else {
            if (i == 0) printf("metadata:\n");
            printf("  %s = %s\n", st.meta_keys[i], st.meta_values[i]);
        }
    }
    if (json) printf("}}\n");
    sf_safetensors_free(&st);
    return EXIT_OK;
}

/* ------------------------------------------------------------------------------ bench */
static double now_seconds(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

static const char *bench_help =
    "usage: shapeflow bench matmul [--threads T] [--sizes 256,512,1024,2048] [--repeat N] [--json]\n"
    "\n"
    "Times C = A B for square float32 matrices with sf_sgemm: one warm-up run, then the median of\n"
    "N runs (default 7, at least 5). --threads uses the built-in pool (default 1).\n"
    "  --json   one line per size: {\"bench\":\"matmul\",\"case\":\"1024\",\"threads\":1,\"median_ms\":..,\"gflops\":..}\n";

static int cmd_bench(int argc, char **argv)
{
    int threads = 1, repeat = 7, json = 0, i, n_sizes = 4, s;
    int sizes[16] = {256, 512, 1024, 2048};
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0};
    sf_thread_pool *pool = NULL;
    if (argc < 2 || is_help(argv[1])) { fputs(bench_help, argc < 2 ? stderr : stdout); return argc < 2 ? EXIT_USAGE : EXIT_OK; }
    if (strcmp(argv[1], "matmul") != 0) return usage_error("bench: unknown benchmark '%s' (have: matmul)", argv[1]);
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(bench_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) {
            if ((threads = parse_count(argv[++i])) < 0 || threads > 256) return usage_error("bench: bad --threads '%s'", argv[i]);
        } else if (strcmp(argv[i], "--repeat") == 0 && i + 1 < argc) {
            if ((repeat = parse_count(argv[++i])) < 0) return usage_error("bench: bad --repeat '%s'", argv[i]);
            if (repeat < 5) repeat = 5;
        } else if (strcmp(argv[i], "--sizes") == 0 && i + 1 < argc) {
            char *p = argv[++i], *end;
            n_sizes = 0;
            while (*p && n_sizes < 16) {
                long v = strtol(p, &end, 10);
                if (end == p || v < 1 || v > 16384) return usage_error("bench: bad --sizes '%s'", argv[i]);
                sizes[n_sizes++] = (int)v;
                p = *end == ',' ? end + 1 : end;
                if (*end && *end != ',') return usage_error("bench: bad --sizes '%s'", argv[i]);
            }
        } else return usage_error("bench matmul: unknown option '%s'", argv[i]);
    }
    if (threads > 1) {
        pool = sf_thread_pool_create(threads);
        sf_context_set_thread_pool(&ctx, pool);
    }
    if (!json) printf("%-6s %8s %12s %10s\n", "size", "threads", "median ms", "GFLOP/s");
    for (s = 0; s < n_sizes; s++) {
        int n = sizes[s], r;
        size_t nn = (size_t)n * n, q;
        float *a = (float *)malloc(nn * 4), *b = (float *)malloc(nn * 4), *c = (float *)malloc(nn * 4);
        double *times = (double *)malloc(sizeof(double) * (size_t)repeat), med, gflops;
        sf_rng rng;
        if (!a || !b || !c || !times) { fprintf(stderr, "shapeflow: bench: out of memory\n"); return EXIT_FAILED; }
        sf_rng_seed(&rng, (uint64_t)n, 0);
        for (q = 0; q < nn; q++) { a[q] = sf_rng_uniform(&rng) - 0.5f; b[q] = sf_rng_uniform(&rng) - 0.5f; c[q] = 0; }
        if (sf_sgemm(&ctx, 0, 0, n, n, n, 1.0f, a, n, b, n, 0.0f, c, n) != SF_OK) {
            fprintf(stderr, "shapeflow: bench: %s\n", ctx.message);
            return EXIT_FAILED;
        }
        for (r = 0; r < repeat; r++) {
            double t0 = now_seconds();
            sf_sgemm(&ctx, 0, 0, n, n, n, 1.0f, a, n, b, n, 0.0f, c, n);
            times[r] = now_seconds() - t0;
        }
        qsort(times, (size_t)repeat, sizeof *times, cmp_double);
        med = repeat % 2 ? times[repeat / 2] : 0.5 * (times[repeat / 2 - 1] + times[repeat / 2]);
        gflops = 2.0 * n * (double)n * n / med * 1e-9;
        if (json) printf("{\"bench\":\"matmul\",\"case\":\"%d\",\"threads\":%d,\"median_ms\":%.4f,\"gflops\":%.2f}\n", n, threads, med * 1e3, gflops);
        else printf("%-6d %8d %12.3f %10.1f\n", n, threads, med * 1e3, gflops);
        fflush(stdout);
        free(a); free(b); free(c); free(times);
    }
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return EXIT_OK;
}

/* ------------------------------------------------------------------------------ main */
static const char *main_help =
    "usage: shapeflow COMMAND [ARGS] [--help]\n"
    "\n"
    "shapeflow " SF_VERSION " - learning on 3D shapes (deformation flows, deformation-guided matching).\n"
    "\n"
    "commands:\n"
    "  ckpt info FILE     list the tensors and metadata of a safetensors checkpoint\n"
    "  bench matmul       time the library's matrix multiply\n"
    "\n"
    "'shapeflow COMMAND --help' explains a command. Exit codes: 0 ok, 1 failed, 2 bad usage.\n";

int main(int argc, char **argv)
{
    if (argc < 2) { fputs(main_help, stderr); return EXIT_USAGE; }
    if (is_help(argv[1])) { fputs(main_help, stdout); return EXIT_OK; }
    if (strcmp(argv[1], "--version") == 0) { printf("shapeflow %s\n", SF_VERSION); return EXIT_OK; }
    if (strcmp(argv[1], "ckpt") == 0) return cmd_ckpt(argc - 1, argv + 1);
    if (strcmp(argv[1], "bench") == 0) return cmd_bench(argc - 1, argv + 1);
    return usage_error("unknown command '%s'", argv[1]);
}
