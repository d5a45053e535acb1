/* The OpenBLAS peer of `shapeflow bench matmul`: the same sizes, warm-up and median, with
   cblas_sgemm. Benchmarks only; the library never links OpenBLAS.
   usage: bench_matmul_openblas [--threads T] [--repeat N]   (prints JSON lines) */
#define _POSIX_C_SOURCE 199309L
#include <cblas.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

extern void openblas_set_num_threads(int);
extern char *openblas_get_corename(void);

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

int main(int argc, char **argv)
{
    int sizes[4] = {256, 512, 1024, 2048}, threads = 1, repeat = 7, s, i;
    for (i = 1; i + 1 < argc; i += 2) {
        if (strcmp(argv[i], "--threads") == 0) threads = atoi(argv[i + 1]);
        else if (strcmp(argv[i], "--repeat") == 0) repeat = atoi(argv[i + 1]);
    }
    if (threads < 1) threads = 1;
    if (repeat < 5) repeat = 5;
    openblas_set_num_threads(threads);
    for (s = 0; s < 4; s++) {
        int n = sizes[s], r;
        size_t nn = (size_t)n * n, q;
        float *a = malloc(nn * 4), *b = malloc(nn * 4), *c = malloc(nn * 4);
        double *times = malloc(sizeof(double) * (size_t)repeat), med;
        for (q = 0; q < nn; q++) { a[q] = (float)(q % 13) / 13.0f - 0.5f; b[q] = (float)(q % 7) / 7.0f - 0.5f; c[q] = 0; }
        cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasNoTrans, n, n, n, 1.0f, a, n, b, n, 0.0f, c, n);
        for (r = 0; r < repeat; r++) {
            double t0 = now_seconds();
            cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasNoTrans, n, n, n, 1.0f, a, n, b, n, 0.0f, c, n);
            times[r] = now_seconds() - t0;
        }
        qsort(times, (size_t)repeat, sizeof *times, cmp_double);
        med = repeat % 2 ? times[repeat / 2] : 0.5 * (times[repeat / 2 - 1] + times[repeat / 2]);
        printf("{\"bench\":\"matmul\",\"peer\":\"openblas\",\"core\":\"%s\",\"case\":\"%d\",\"threads\":%d,\"median_ms\":%.4f,\"gflops\":%.2f}\n",
               openblas_get_corename(), n, threads, med * 1e3, 2.0 * n * (double)n * n / med * 1e-9);
        fflush(stdout);
        free(a); free(b); free(c); free(times);
    }
    return 0;
}
