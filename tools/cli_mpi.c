/* The CLI's data-parallel hook: in build/shapeflow-mpi (make mpi, compiled with mpicc and
   -DSF_CLI_MPI) `flow train` runs one replica per MPI rank, gradients summed through
   examples/sf_mpi.h; in the plain build these do nothing and a run has one replica. */
#define _POSIX_C_SOURCE 200809L
#ifdef SF_CLI_MPI
#include <mpi.h>
#endif
#include "cli.h"
#ifdef SF_CLI_MPI
#include "../examples/sf_mpi.h"

static sf_mpi cli_mpi;           /* one per process: MPI itself is process-wide state */
static int cli_mpi_started;

void flow_mpi_attach(sf_context *ctx)
{
    int inited = 0;
    MPI_Initialized(&inited);
    if (!inited) { MPI_Init(NULL, NULL); cli_mpi_started = 1; }
    if (sf_mpi_attach(ctx, &cli_mpi, MPI_COMM_WORLD) != 0) { fprintf(stderr, "shapeflow: MPI: out of memory\n"); MPI_Abort(MPI_COMM_WORLD, 1); }
}
void flow_mpi_detach(sf_context *ctx)
{
    ctx->allreduce = NULL;
    free(cli_mpi.gathered);
    cli_mpi.gathered = NULL;
    if (cli_mpi_started) { MPI_Finalize(); cli_mpi_started = 0; }
}
#else
void flow_mpi_attach(sf_context *ctx) { if (ctx->n_replicas < 1) ctx->n_replicas = 1; }
void flow_mpi_detach(sf_context *ctx) { (void)ctx; }
#endif
