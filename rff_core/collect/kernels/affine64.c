/* y = b + sum_i x[:, i] * wt[i] in float64, the input index i ascending: the loop of
 * rff_core.collect.policy64.affine64 in C, producing the same bits.
 *
 * Compiled with -ffp-contract=off and without -ffast-math or -march (see rff_core/collect/native64.py): every
 * product and every sum is one IEEE 754 double operation, rounded on its own (no FMA contraction, no
 * reassociation), so the result does not depend on the compiler's vectorisation or on the CPU. The inner loop
 * runs over independent output columns; the order of the terms of each sum is fixed by the middle loop.
 */
#include <stddef.h>

void rff_affine64(const double *restrict x, const double *restrict wt, const double *restrict b,
                  double *restrict y, ptrdiff_t rows, ptrdiff_t n_in, ptrdiff_t n_out) {
    for (ptrdiff_t r = 0; r < rows; ++r)
        for (ptrdiff_t c = 0; c < n_out; ++c) y[r * n_out + c] = b[c];
    /* i outermost: weight row i is read once for all rows (the batch's outputs stay in cache). */
    for (ptrdiff_t i = 0; i < n_in; ++i) {
        const double *wi = wt + i * n_out;
        for (ptrdiff_t r = 0; r < rows; ++r) {
            const double xi = x[r * n_in + i];
            double *yr = y + r * n_out;
            for (ptrdiff_t c = 0; c < n_out; ++c) {
                const double term = xi * wi[c];
                yr[c] = yr[c] + term;
            }
        }
    }
}
