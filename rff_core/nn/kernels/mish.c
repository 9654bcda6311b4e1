/* Single-pass Mish kernels for contiguous float32 CPU buffers (see rff_core/nn/native.py).
 *
 *   mish(x)      = x * tanh(softplus(x)) = x * q / (q + 2),  q = e^x (e^x + 2)
 *   mish'(x)     = tanh(softplus(x)) + x * sigmoid(x) * (1 - tanh^2(softplus(x)))
 *
 * Written as plain loops so the compiler vectorises them (with -O3 -ffast-math it calls the vector expf
 * of glibc's libmvec). exp is clamped at x = 20, where tanh(softplus(x)) == 1 in float32.
 *
 * `threads` is torch's intra-op thread count, passed explicitly because this library's OpenMP runtime
 * need not be the one torch was built with. The serial loop is kept separate from the OpenMP one: GCC's
 * `if(...)` fallback of a `parallel for simd` region runs unvectorised (measured 10x slower here).
 */
#include <math.h>
#include <stddef.h>

/* Below this many elements a second thread costs more than it saves. */
#define RFF_PARALLEL_MIN 32768

static inline float mish_value(float x) {
    const float e = expf(fminf(x, 20.0f));
    const float q = e * (e + 2.0f);
    return x * q / (q + 2.0f);
}

static inline float mish_derivative(float x, float *value) {
    const float e = expf(fminf(x, 20.0f));
    const float q = e * (e + 2.0f);
    const float tsp = q / (q + 2.0f);
    const float sig = e / (e + 1.0f);
    *value = x * tsp;
    return tsp + x * sig * (1.0f - tsp * tsp);
}

void rff_mish_forward(const float *restrict x, float *restrict y, ptrdiff_t n, int threads) {
    if (threads > 1 && n >= RFF_PARALLEL_MIN) {
#pragma omp parallel for simd schedule(static) num_threads(threads)
        for (ptrdiff_t i = 0; i < n; ++i) y[i] = mish_value(x[i]);
    } else {
        for (ptrdiff_t i = 0; i < n; ++i) y[i] = mish_value(x[i]);
    }
}

void rff_mish_forward_derivative(const float *restrict x, float *restrict y, float *restrict d, ptrdiff_t n,
                                 int threads) {
    if (threads > 1 && n >= RFF_PARALLEL_MIN) {
#pragma omp parallel for simd schedule(static) num_threads(threads)
        for (ptrdiff_t i = 0; i < n; ++i) d[i] = mish_derivative(x[i], &y[i]);
    } else {
        for (ptrdiff_t i = 0; i < n; ++i) d[i] = mish_derivative(x[i], &y[i]);
    }
}

/* The same with a bias added first: y = mish(x + b), x viewed as [groups, rows, cols] (C order) and b as
 * [groups, cols], so that a GEMM without its bias (beta = 0: no broadcast copy of the bias into the output
 * first) and this one pass replace a GEMM with bias followed by a separate activation pass. `groups` > 1 is a
 * stack of independent layers (the twin Q heads), each with its own bias row. */
void rff_mish_bias_forward(const float *restrict x, const float *restrict b, float *restrict y, ptrdiff_t groups,
                           ptrdiff_t rows, ptrdiff_t cols, int threads) {
    const ptrdiff_t total_rows = groups * rows;
    if (threads > 1 && total_rows * cols >= RFF_PARALLEL_MIN) {
#pragma omp parallel for schedule(static) num_threads(threads)
        for (ptrdiff_t r = 0; r < total_rows; ++r) {
            const float *restrict br = b + (r / rows) * cols;
            const float *restrict xr = x + r * cols;
            float *restrict yr = y + r * cols;
#pragma omp simd
            for (ptrdiff_t j = 0; j < cols; ++j) yr[j] = mish_value(xr[j] + br[j]);
        }
    } else {
        for (ptrdiff_t r = 0; r < total_rows; ++r) {
            const float *restrict br = b + (r / rows) * cols;
            const float *restrict xr = x + r * cols;
            float *restrict yr = y + r * cols;
            for (ptrdiff_t j = 0; j < cols; ++j) yr[j] = mish_value(xr[j] + br[j]);
        }
    }
}

void rff_mish_bias_forward_derivative(const float *restrict x, const float *restrict b, float *restrict y,
                                      float *restrict d, ptrdiff_t groups, ptrdiff_t rows, ptrdiff_t cols,
                                      int threads) {
    const ptrdiff_t total_rows = groups * rows;
    if (threads > 1 && total_rows * cols >= RFF_PARALLEL_MIN) {
#pragma omp parallel for schedule(static) num_threads(threads)
        for (ptrdiff_t r = 0; r < total_rows; ++r) {
            const float *restrict br = b + (r / rows) * cols;
            const float *restrict xr = x + r * cols;
            float *restrict yr = y + r * cols;
            float *restrict dr = d + r * cols;
#pragma omp simd
            for (ptrdiff_t j = 0; j < cols; ++j) dr[j] = mish_derivative(xr[j] + br[j], &yr[j]);
        }
    } else {
        for (ptrdiff_t r = 0; r < total_rows; ++r) {
            const float *restrict br = b + (r / rows) * cols;
            const float *restrict xr = x + r * cols;
            float *restrict yr = y + r * cols;
            float *restrict dr = d + r * cols;
            for (ptrdiff_t j = 0; j < cols; ++j) dr[j] = mish_derivative(xr[j] + br[j], &yr[j]);
        }
    }
}
