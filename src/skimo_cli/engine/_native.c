/* Element-wise kernels of skimo's CPU hot paths (loaded by native.py through ctypes).
 *
 * Eager PyTorch computes ELU(x) as three passes over memory (exp, -1, clamp; F.elu's expm1
 * path is slower still) and LayerNorm + tanh of a feature-major [u, M] activation as seven.
 * These loops do each in one pass (LayerNorm: two, the second from L2): AVX-512 intrinsics
 * when the build targets it (-march=native on such a CPU), otherwise plain loops the compiler
 * vectorises. Every kernel works on float32 with the innermost dimension contiguous; the outer
 * dimensions take element strides, so a view of a bigger buffer can be passed as is.
 *
 * expm1 below: Cody-Waite range reduction v = k ln2 + r, |r| <= ln2/2, e^r - 1 = r + r^2 P(r)
 * with P of degree 4 (fitted here to a relative error of 3e-8 on that interval), and
 * e^v - 1 = 2^k (e^r - 1) + (2^k - 1), which has no cancellation near 0; tests compare it with
 * torch.expm1 over the whole float range.
 */

#include <stdint.h>
#include <string.h>

#define LN2_HI 0.693145751953125f
#define LN2_LO 1.428606765330187045e-06f
#define P0 0.4999999403953552f
#define P1 0.1666652113199234f
#define P2 0.04166838899254799f
#define P3 0.00836874544620514f
#define P4 0.0013814539415761828f

static inline float expm1_f(float v) {
    v = v < -80.0f ? -80.0f : (v > 80.0f ? 80.0f : v);
    /* round(v / ln2) by the 1.5 * 2^23 trick (vectorises, unlike roundf) */
    float kf = v * 1.44269504088896341f + 12582912.0f;
    float k = kf - 12582912.0f;
    float r = v - k * LN2_HI;
    r = r - k * LN2_LO;
    float p = P4;
    p = p * r + P3;
    p = p * r + P2;
    p = p * r + P1;
    p = p * r + P0;
    float q = p * r * r + r; /* e^r - 1 */
    int32_t ki;
    memcpy(&ki, &kf, 4);
    ki -= 0x4B400000; /* k as an integer */
    float s = 1.0f;
    int32_t bits;
    memcpy(&bits, &s, 4);
    bits += ki * (1 << 23); /* 2^k */
    memcpy(&s, &bits, 4);
    return s * q + (s - 1.0f); /* 2^k (e^r - 1) + 2^k - 1: exact e^r - 1 when k = 0 */
}

/* tanh(t) = expm1(2t) / (expm1(2t) + 2), on |t| (|t| >= 20 gives 1 in float), sign restored */
static inline float tanh_f(float t) {
    float a = t < 0.0f ? -t : t;
    a = a > 20.0f ? 20.0f : a;
    float e = expm1_f(2.0f * a);
    float y = e / (e + 2.0f);
    return t < 0.0f ? -y : y;
}

#ifdef __AVX512F__
#include <immintrin.h>
/* The same two functions on 16 floats (AVX-512: vscalefps for 2^k, a reciprocal estimate
 * refined by one Newton step instead of a division). */
static inline __m512 expm1_512(__m512 v) {
    const __m512 one = _mm512_set1_ps(1.0f);
    /* constants first: min/max return their second operand when one is NaN (NaN stays) */
    v = _mm512_max_ps(_mm512_set1_ps(-80.0f), _mm512_min_ps(_mm512_set1_ps(80.0f), v));
    __m512 k = _mm512_roundscale_ps(_mm512_mul_ps(v, _mm512_set1_ps(1.44269504088896341f)),
                                    _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m512 r = _mm512_fnmadd_ps(k, _mm512_set1_ps(LN2_HI), v);
    r = _mm512_fnmadd_ps(k, _mm512_set1_ps(LN2_LO), r);
    __m512 p = _mm512_set1_ps(P4);
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(P3));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(P2));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(P1));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(P0));
    __m512 q = _mm512_fmadd_ps(p, _mm512_mul_ps(r, r), r); /* e^r - 1 */
    __m512 s = _mm512_scalef_ps(one, k);                    /* 2^k */
    return _mm512_fmadd_ps(s, q, _mm512_sub_ps(s, one));    /* 2^k (e^r - 1) + 2^k - 1 */
}

/* ELU(x) = max(x, e^min(x,0) - 1): for x > 0 the second term is 0 < x; for x <= 0 it is
 * e^x - 1 >= x. max returns its second operand x when either is NaN, so NaN passes through. */
static inline __m512 elu_512(__m512 x) {
    return _mm512_max_ps(expm1_512(_mm512_min_ps(x, _mm512_setzero_ps())), x);
}

/* tanh(t) = t P(t^2) / Q(t^2) on |t| <= 9 (t clamped there: tanh(9) is 1 to float precision),
 * P and Q of degree 4, fitted here (Loeb / Lawson iterations on the relative error, float64;
 * max relative error 3e-7 evaluated in float32); the division is a reciprocal estimate and one
 * Newton step; the result is clamped to [-1, 1]. Odd by construction; NaN passes through the
 * clamps (constants first). */
static inline __m512 tanh_512(__m512 t) {
    const __m512 two = _mm512_set1_ps(2.0f);
    __m512 x = _mm512_max_ps(_mm512_set1_ps(-9.0f), _mm512_min_ps(_mm512_set1_ps(9.0f), t));
    __m512 z = _mm512_mul_ps(x, x);
    __m512 p = _mm512_set1_ps(1.3382983610199517e-08f);
    p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(2.0630275685107335e-05f));
    p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(0.0034969081170856953f));
    p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(0.13382147252559662f));
    p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(1.0f));
    __m512 q = _mm512_set1_ps(7.788374887240934e-07f);
    q = _mm512_fmadd_ps(q, z, _mm512_set1_ps(0.00032877709600143135f));
    q = _mm512_fmadd_ps(q, z, _mm512_set1_ps(0.025882037356495857f));
    q = _mm512_fmadd_ps(q, z, _mm512_set1_ps(0.4671546518802643f));
    q = _mm512_fmadd_ps(q, z, _mm512_set1_ps(1.0f));
    __m512 inv = _mm512_rcp14_ps(q);
    inv = _mm512_mul_ps(inv, _mm512_fnmadd_ps(q, inv, two)); /* Newton: inv (2 - q inv) */
    __m512 y = _mm512_mul_ps(_mm512_mul_ps(x, p), inv);
    /* the fit's error may put |y| a rounding above 1 near the clamp: keep |tanh| <= 1 */
    return _mm512_max_ps(_mm512_set1_ps(-1.0f), _mm512_min_ps(_mm512_set1_ps(1.0f), y));
}

static inline __mmask16 tail_mask(long left) {
    return left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1u);
}
#endif

/* y[j] = ELU(x[j]) for j < m (y may be x); NaN passes through. */
static inline void elu_row(const float *x, float *y, long m) {
#ifdef __AVX512F__
    for (long j = 0; j < m; j += 16) {
        __mmask16 mk = tail_mask(m - j);
        _mm512_mask_storeu_ps(y + j, mk, elu_512(_mm512_maskz_loadu_ps(mk, x + j)));
    }
#else
#pragma omp simd
    for (long j = 0; j < m; j++) {
        float v = x[j];
        float e = expm1_f(v < 0.0f ? v : 0.0f);
        y[j] = v <= 0.0f ? e : v;
    }
#endif
}

/* In place ELU (alpha = 1) of x[i0, i1, j], i0 < n0, i1 < n1, j < m (strides s0, s1, 1). */
void skimo_elu(float *x, long n0, long s0, long n1, long s1, long m) {
    for (long i0 = 0; i0 < n0; i0++) {
        for (long i1 = 0; i1 < n1; i1++) {
            float *p = x + i0 * s0 + i1 * s1;
            elu_row(p, p, m);
        }
    }
}

/* y = ELU(x) for n contiguous floats (y may be x). */
void skimo_elu_out(const float *x, float *y, long n) { elu_row(x, y, n); }

#define LN_BLOCK 256

/* LayerNorm over the feature dimension of a feature-major activation, then tanh:
 *   out[e, i, j] = tanh(y[e, i, j] * w[e, i] / sqrt(sum_i y[e, i, j]^2 + eps) + b[e, i])
 * for e < ne, i < u, j < m; y already centred over i (its layer has centred weights), w the
 * LayerNorm weight times sqrt(u), eps = u * the LayerNorm epsilon, so this is
 * tanh(LN(y) * weight + bias). y strides (sye, syu, 1), out strides (soe, sou, 1); out may be
 * y. Columns go in blocks of LN_BLOCK so the second pass reads y from cache. */
void skimo_ln_tanh(const float *y, long ne, long sye, long u, long syu, long m, const float *w,
                   const float *b, float eps, float *out, long soe, long sou) {
    float rs[LN_BLOCK];
    for (long e = 0; e < ne; e++) {
        const float *ye = y + e * sye;
        float *oe = out + e * soe;
        const float *we = w + e * u, *be = b + e * u;
        for (long j0 = 0; j0 < m; j0 += LN_BLOCK) {
            long bw = m - j0 < LN_BLOCK ? m - j0 : LN_BLOCK;
            for (long j = 0; j < bw; j++) rs[j] = 0.0f;
            for (long i = 0; i < u; i++) {
                const float *row = ye + i * syu + j0;
#pragma omp simd
                for (long j = 0; j < bw; j++) rs[j] += row[j] * row[j];
            }
#pragma omp simd
            for (long j = 0; j < bw; j++) rs[j] = 1.0f / __builtin_sqrtf(rs[j] + eps);
            for (long i = 0; i < u; i++) {
                const float *row = ye + i * syu + j0;
                float *orow = oe + i * sou + j0;
                float wi = we[i], bi = be[i];
#ifdef __AVX512F__
                __m512 wv = _mm512_set1_ps(wi), bv = _mm512_set1_ps(bi);
                for (long j = 0; j < bw; j += 16) {
                    __mmask16 mk = tail_mask(bw - j);
                    __m512 sc = _mm512_mul_ps(wv, _mm512_maskz_loadu_ps(mk, rs + j));
                    __m512 t = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mk, row + j), sc, bv);
                    _mm512_mask_storeu_ps(orow + j, mk, tanh_512(t));
                }
#else
#pragma omp simd
                for (long j = 0; j < bw; j++) orow[j] = tanh_f(row[j] * (wi * rs[j]) + bi);
#endif
            }
        }
    }
}

/* The ELU backward from its output: dst = g * (1 + min(out, 0)) (ELU'(x) = 1 for x > 0, e^x =
 * out + 1 otherwise), n contiguous floats; dst may be g. */
void skimo_elu_grad(const float *g, const float *out, float *dst, long n) {
#pragma omp simd
    for (long j = 0; j < n; j++) {
        float o = out[j];
        float m = o < 0.0f ? o : 0.0f;
        dst[j] = g[j] * m + g[j];
    }
}
