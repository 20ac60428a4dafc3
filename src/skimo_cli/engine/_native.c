/* Element-wise kernels of skimo's CPU hot paths (loaded by native.py through ctypes).
 *
 * Eager PyTorch computes ELU(x) as three passes over memory (exp, -1, clamp; F.elu's expm1
 * path is slower still) and LayerNorm + tanh of a feature-major [u, M] activation as seven.
 * These loops do each in one pass (LayerNorm: two, the second from L2): AVX-512 intrinsics
 * when the build targets it (-march=native on such a CPU), otherwise plain loops the compiler
 * vectorises. Every kernel works on float32 with the innermost dimension contiguous; the outer
 * dimensions take element strides, so a view of a bigger buffer can be passed as is. The
 * Monte-Carlo KL's round trip (tanh, clamp, atanh and six moments over K samples: ~20 PyTorch
 * passes over [K, ..., D]) is one pass here too (AVX-512 only: its plain loop calls libm).
 *
 * expm1 below: Cody-Waite range reduction v = k ln2 + r, |r| <= ln2/2, e^r - 1 = r + r^2 P(r)
 * with P of degree 4 (fitted here to a relative error of 3e-8 on that interval), and
 * e^v - 1 = 2^k (e^r - 1) + (2^k - 1), which has no cancellation near 0; tests compare it with
 * torch.expm1 over the whole float range.
 */

#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif

/* Threads. Built with -fopenmp, the kernels split their work over an OpenMP team. native.py
 * switches that on (skimo_set_parallel) only when this library shares PyTorch's OpenMP
 * runtime -- the team is then torch's own intra-op pool, whose workers are already awake, and
 * its size follows torch.set_num_threads -- and only for work of at least the given size.
 * The work is always cut into the same pieces, whatever the team: fixed chunks of PAR_CHUNK
 * floats (a multiple of every vector width), rows, tiles, and for the one reduction over rows
 * (the critic block's parameter gradients) fixed row blocks whose partial sums are added in
 * block order, so every result is the same for any number of threads. */
static long par_min = 0; /* the least work (elements) that gets a team; 0: none does */
#define PAR_CHUNK 4096L
#define PAR_ON(work) (par_min > 0 && (long)(work) >= par_min)

void skimo_set_parallel(long min_work) { par_min = min_work; }

/* omp_get_max_threads() of the calling thread, or 0 when built without OpenMP */
int skimo_omp_max_threads(void) {
#ifdef _OPENMP
    return omp_get_max_threads();
#else
    return 0;
#endif
}

/* The size of the team a kernel over `work` elements runs on (1: the calling thread alone). */
int skimo_team_size(long work) {
    int n = 1;
#pragma omp parallel if (PAR_ON(work))
    {
#ifdef _OPENMP
        if (omp_get_thread_num() == 0) n = omp_get_num_threads();
#endif
    }
    return n;
}

static inline long min_l(long a, long b) { return a < b ? a : b; }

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

/* y = ELU(x) for n contiguous floats (y may be x), in chunks of PAR_CHUNK. */
void skimo_elu_out(const float *x, float *y, long n) {
    long nc = (n + PAR_CHUNK - 1) / PAR_CHUNK;
#pragma omp parallel for schedule(static) if (PAR_ON(n))
    for (long c = 0; c < nc; c++)
        elu_row(x + c * PAR_CHUNK, y + c * PAR_CHUNK, min_l(PAR_CHUNK, n - c * PAR_CHUNK));
}

/* In place ELU (alpha = 1) of x[i0, i1, j], i0 < n0, i1 < n1, j < m (strides s0, s1, 1). */
void skimo_elu(float *x, long n0, long s0, long n1, long s1, long m) {
    if ((n1 == 1 || s1 == m) && (n0 == 1 || s0 == n1 * m)) { /* contiguous */
        skimo_elu_out(x, x, n0 * n1 * m);
        return;
    }
#pragma omp parallel for collapse(2) schedule(static) if (PAR_ON(n0 * n1 * m))
    for (long i0 = 0; i0 < n0; i0++) {
        for (long i1 = 0; i1 < n1; i1++) {
            float *p = x + i0 * s0 + i1 * s1;
            elu_row(p, p, m);
        }
    }
}

#define LN_BLOCK 256

/* LayerNorm over the feature dimension of a feature-major activation, then tanh:
 *   out[e, i, j] = tanh(y[e, i, j] * w[e, i] / sqrt(sum_i y[e, i, j]^2 + eps) + b[e, i])
 * for e < ne, i < u, j < m; y already centred over i (its layer has centred weights), w the
 * LayerNorm weight times sqrt(u), eps = u * the LayerNorm epsilon, so this is
 * tanh(LN(y) * weight + bias). y strides (sye, syu, 1), out strides (soe, sou, 1); out may be
 * y. Columns go in blocks of LN_BLOCK so the second pass reads y from cache. */
void skimo_ln_tanh(const float *y, long ne, long sye, long u, long syu, long m, const float *w,
                   const float *b, float eps, float *out, long soe, long sou) {
    long nb = (m + LN_BLOCK - 1) / LN_BLOCK;
#pragma omp parallel for collapse(2) schedule(static) if (PAR_ON(ne * u * m))
    for (long e = 0; e < ne; e++) {
        for (long jb = 0; jb < nb; jb++) {
            float rs[LN_BLOCK];
            const float *ye = y + e * sye;
            float *oe = out + e * soe;
            const float *we = w + e * u, *be = b + e * u;
            long j0 = jb * LN_BLOCK;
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
static inline void elu_grad_run(const float *g, const float *out, float *dst, long n) {
#pragma omp simd
    for (long j = 0; j < n; j++) {
        float o = out[j];
        float m = o < 0.0f ? o : 0.0f;
        dst[j] = g[j] * m + g[j];
    }
}

void skimo_elu_grad(const float *g, const float *out, float *dst, long n) {
    long nc = (n + PAR_CHUNK - 1) / PAR_CHUNK;
#pragma omp parallel for schedule(static) if (PAR_ON(n))
    for (long c = 0; c < nc; c++) {
        long o = c * PAR_CHUNK;
        elu_grad_run(g + o, out + o, dst + o, min_l(PAR_CHUNK, n - o));
    }
}

/* ---------------------------------------------------------------------------------------------
 * Moments of the Monte-Carlo KL's round-tripped samples (distributions._RoundTripMoments).
 *
 * For each element i < p and sample k < K: eps = noise[k, i], x = loc[i] + scale[i] * eps,
 * y = tanh(x), mask = [|y| <= RT_CLAMP], x' = atanh(clamp(y, +-RT_CLAMP)), d = x' - center[i];
 * out[0] = E d, out[1] = E d^2 and, with need_grad, out[2] = E mask, out[3] = E mask*eps,
 * out[4] = E mask*d, out[5] = E mask*eps*d (rows of p floats; E = mean over the K samples).
 *
 * The round trip is done literally in float32, as PyTorch's ops do it: tanh saturates to
 * +-1 (then clamps to RT_CLAMP, the largest float below 1, as float(0.99999997) is) and the
 * atanh of the clamped value carries the float rounding. tanh(x) = e / (e + 2) with
 * e = expm1(2|x|) (error a few 1e-8 relative near 0, far below an ulp near saturation, where
 * the rounding decides the clamp); atanh(a) = log1p(2a + 2a * a / (1 - a)) / 2 with log1p from
 * log(w), w = 1 + u rounded, plus the correction (u - (w - 1)) / w, and
 * log(2^e m) = e ln2 + f - s (f - R(s^2)), f = m - 1 exact, s = f / (2 + f), R the series of
 * 2 atanh(s) - 2 s (exact rational coefficients; truncation below 1e-9 relative for m in
 * [sqrt(1/2), sqrt(2))). Tests compare every moment with the PyTorch ops on saturating and
 * non-saturating inputs. Samples go in tiles of RT_TILE elements, so the six accumulator rows
 * of a tile stay in L1 while all K noise rows stream through.
 */
#define RT_TILE 512
#define RT_CLAMP 0.99999994f

#ifdef __AVX512F__
static inline __m512 recip_512(__m512 q) { /* 1 / q: estimate + one Newton step (~1 ulp) */
    __m512 inv = _mm512_rcp14_ps(q);
    return _mm512_mul_ps(inv, _mm512_fnmadd_ps(q, inv, _mm512_set1_ps(2.0f)));
}

/* log1p(u) for finite u >= 0 */
static inline __m512 log1p_512(__m512 u) {
    const __m512 one = _mm512_set1_ps(1.0f);
    __m512 w = _mm512_add_ps(one, u);
    __m512 corr = _mm512_mul_ps(_mm512_sub_ps(u, _mm512_sub_ps(w, one)), recip_512(w));
    __m512 e = _mm512_getexp_ps(w);
    __m512 m = _mm512_getmant_ps(w, _MM_MANT_NORM_1_2, _MM_MANT_SIGN_zero); /* [1, 2) */
    __mmask16 big = _mm512_cmp_ps_mask(m, _mm512_set1_ps(1.41421356f), _CMP_GT_OQ);
    m = _mm512_mask_mul_ps(m, big, m, _mm512_set1_ps(0.5f));
    e = _mm512_mask_add_ps(e, big, e, one);
    __m512 f = _mm512_sub_ps(m, one);
    __m512 s = _mm512_mul_ps(f, recip_512(_mm512_add_ps(f, _mm512_set1_ps(2.0f))));
    __m512 z = _mm512_mul_ps(s, s);
    __m512 r = _mm512_set1_ps(2.0f / 9.0f);
    r = _mm512_fmadd_ps(r, z, _mm512_set1_ps(2.0f / 7.0f));
    r = _mm512_fmadd_ps(r, z, _mm512_set1_ps(2.0f / 5.0f));
    r = _mm512_fmadd_ps(r, z, _mm512_set1_ps(2.0f / 3.0f));
    r = _mm512_mul_ps(r, z);                                    /* R(s^2) */
    __m512 logm = _mm512_fnmadd_ps(s, _mm512_sub_ps(f, r), f);  /* f - s (f - R) */
    __m512 lo = _mm512_fmadd_ps(e, _mm512_set1_ps(LN2_LO), corr);
    return _mm512_fmadd_ps(e, _mm512_set1_ps(LN2_HI), _mm512_add_ps(logm, lo));
}

/* atanh(clamp(tanh(x), +-RT_CLAMP)) and the mask [|tanh x| <= RT_CLAMP] */
static inline __m512 round_trip_512(__m512 x, __mmask16 *inside) {
    const __m512 sign = _mm512_set1_ps(-0.0f);
    __m512 ax = _mm512_min_ps(_mm512_set1_ps(20.0f), _mm512_andnot_ps(sign, x));
    __m512 e = expm1_512(_mm512_add_ps(ax, ax));
    __m512 inv = recip_512(_mm512_add_ps(e, _mm512_set1_ps(2.0f)));
    /* |tanh x| = e / (e + 2) below 1; 1 - 2 / (e + 2) from 1 on, exact to well below an ulp
     * where |tanh x| nears 1 (e + 2 there carries a rounding of e's size) */
    __mmask16 big = _mm512_cmp_ps_mask(ax, _mm512_set1_ps(1.0f), _CMP_GE_OQ);
    __m512 one_minus = _mm512_fnmadd_ps(_mm512_set1_ps(2.0f), inv, _mm512_set1_ps(1.0f));
    __m512 a = _mm512_mask_blend_ps(big, _mm512_mul_ps(e, inv), one_minus);
    *inside = _mm512_cmp_ps_mask(a, _mm512_set1_ps(RT_CLAMP), _CMP_LE_OQ);
    a = _mm512_min_ps(a, _mm512_set1_ps(RT_CLAMP));
    __m512 t = _mm512_add_ps(a, a);
    __m512 oma = _mm512_sub_ps(_mm512_set1_ps(1.0f), a);
    __m512 u = _mm512_fmadd_ps(_mm512_mul_ps(t, a), recip_512(oma), t); /* 2a / (1 - a) */
    __m512 h = _mm512_mul_ps(_mm512_set1_ps(0.5f), log1p_512(u));
    return _mm512_or_ps(h, _mm512_and_ps(sign, x)); /* sign of x */
}
#endif

#ifdef __AVX512F__
/* One sample of 16 elements into the six register accumulators acc[0..5]. */
static inline __attribute__((always_inline)) void rt_step(__m512 eps, __m512 lc, __m512 sc,
                                                          __m512 ct, __m512 *acc, int need_grad) {
    __mmask16 inside;
    __m512 d = _mm512_sub_ps(round_trip_512(_mm512_fmadd_ps(sc, eps, lc), &inside), ct);
    acc[0] = _mm512_add_ps(acc[0], d);
    acc[1] = _mm512_fmadd_ps(d, d, acc[1]);
    if (need_grad) {
        acc[2] = _mm512_mask_add_ps(acc[2], inside, acc[2], _mm512_set1_ps(1.0f));
        acc[3] = _mm512_mask_add_ps(acc[3], inside, acc[3], eps);
        acc[4] = _mm512_mask_add_ps(acc[4], inside, acc[4], d);
        acc[5] = _mm512_mask3_fmadd_ps(eps, d, acc[5], inside);
    }
}

#define RT_SAMPLES 8

/* One tile of tw <= RT_TILE elements: per 16 elements, RT_SAMPLES samples at a time go into
 * register accumulators (the noise rows stream: RT_SAMPLES sequential reads), which are then
 * added to the tile's accumulator rows in acc (L1). */
static inline __attribute__((always_inline)) void rt_tile(
    const float *loc, const float *scale, const float *noise, const float *center, long k,
    long p, float *out, long i0, long tw, int need_grad) {
    float acc[6][RT_TILE];
    const int rows = need_grad ? 6 : 2;
    for (int r = 0; r < rows; r++) memset(acc[r], 0, (size_t)tw * sizeof(float));
    for (long s0 = 0; s0 < k; s0 += RT_SAMPLES) {
        long s1 = k - s0 < RT_SAMPLES ? k : s0 + RT_SAMPLES;
        for (long j = 0; j < tw; j += 16) {
            __mmask16 mk = tail_mask(tw - j);
            long i = i0 + j;
            __m512 a[6];
            for (int r = 0; r < rows; r++) a[r] = _mm512_maskz_loadu_ps(mk, acc[r] + j);
            __m512 lc = _mm512_maskz_loadu_ps(mk, loc + i);
            __m512 sc = _mm512_maskz_loadu_ps(mk, scale + i);
            __m512 ct = _mm512_maskz_loadu_ps(mk, center + i);
            for (long s = s0; s < s1; s++)
                rt_step(_mm512_maskz_loadu_ps(mk, noise + s * p + i), lc, sc, ct, a, need_grad);
            for (int r = 0; r < rows; r++) _mm512_mask_storeu_ps(acc[r] + j, mk, a[r]);
        }
    }
    const __m512 kv = _mm512_set1_ps((float)k);
    for (int r = 0; r < rows; r++) {
        for (long j = 0; j < tw; j += 16) {
            __mmask16 mk = tail_mask(tw - j);
            __m512 v = _mm512_div_ps(_mm512_maskz_loadu_ps(mk, acc[r] + j), kv);
            _mm512_mask_storeu_ps(out + r * p + i0 + j, mk, v);
        }
    }
}
#endif

void skimo_rt_moments(const float *loc, const float *scale, const float *noise,
                      const float *center, long k, long p, float *out, int need_grad) {
    long nt = (p + RT_TILE - 1) / RT_TILE;
#ifdef __AVX512F__
#pragma omp parallel for schedule(static) if (PAR_ON(p * k))
    for (long it = 0; it < nt; it++) {
        long i0 = it * RT_TILE;
        long tw = p - i0 < RT_TILE ? p - i0 : RT_TILE;
        if (need_grad)
            rt_tile(loc, scale, noise, center, k, p, out, i0, tw, 1);
        else
            rt_tile(loc, scale, noise, center, k, p, out, i0, tw, 0);
    }
#else
    const int rows = need_grad ? 6 : 2;
#pragma omp parallel for schedule(static) if (PAR_ON(p * k))
    for (long it = 0; it < nt; it++) {
        long i0 = it * RT_TILE;
        long tw = p - i0 < RT_TILE ? p - i0 : RT_TILE;
        for (int r = 0; r < rows; r++) memset(out + r * p + i0, 0, (size_t)tw * sizeof(float));
        for (long s = 0; s < k; s++) {
            const float *ns = noise + s * p + i0;
            for (long j = 0; j < tw; j++) {
                long i = i0 + j;
                float eps = ns[j];
                float y = tanhf(loc[i] + scale[i] * eps);
                float in = fabsf(y) <= RT_CLAMP ? 1.0f : 0.0f;
                y = y > RT_CLAMP ? RT_CLAMP : (y < -RT_CLAMP ? -RT_CLAMP : y);
                float d = atanhf(y) - center[i];
                out[i] += d;
                out[p + i] += d * d;
                if (need_grad) {
                    out[2 * p + i] += in;
                    out[3 * p + i] += in * eps;
                    out[4 * p + i] += in * d;
                    out[5 * p + i] += in * eps * d;
                }
            }
        }
        for (int r = 0; r < rows; r++) {
            float *o = out + r * p + i0;
            for (long j = 0; j < tw; j++) o[j] /= (float)k;
        }
    }
#endif
}

/* 1 when this build has the AVX-512 kernels (the plain loops above call libm per value). */
int skimo_simd(void) {
#ifdef __AVX512F__
    return 1;
#else
    return 0;
#endif
}

/* ---------------------------------------------------------------------------------------------
 * The Critic heads' input block, row-major (nets._CriticInput): for row r < m and head e < ne,
 * v = y[r, e*u : (e+1)*u] + bias[e]  (y: the shared first matmul x @ [W_0 ... W_E-1], row
 * stride ldy), LayerNorm over the u features (mean, biased variance, eps inside the sqrt, as
 * F.layer_norm), then tanh(xhat * lnw[e] + lnb[e]) into out[e, r, :]. Saves xhat[e, r, :] and
 * rstd[e, r] for the backward when xhat is not NULL. u must be a multiple of 16.
 */
#ifdef __AVX512F__
#define V16(p) _mm512_loadu_ps(p)
#endif

#define CR_ROWS 8 /* rows per block: independent reductions, so their latencies overlap */

void skimo_critic_in_fwd(const float *y, long ldy, long m, long ne, long u, const float *bias,
                         const float *lnw, const float *lnb, float eps, float *out,
                         float *xhat, float *rstd) {
    long nb = (m + CR_ROWS - 1) / CR_ROWS;
#pragma omp parallel for collapse(2) schedule(static) if (PAR_ON(ne * m * u))
    for (long e = 0; e < ne; e++) {
        for (long rb = 0; rb < nb; rb++) {
            const float *be = bias + e * u, *we = lnw + e * u, *bb = lnb + e * u;
            long r0 = rb * CR_ROWS;
            long nr = m - r0 < CR_ROWS ? m - r0 : CR_ROWS;
#ifdef __AVX512F__
            const float *yr[CR_ROWS];
            /* rows past the end repeat the last one (computed, never stored) */
            for (int i = 0; i < CR_ROWS; i++)
                yr[i] = y + (r0 + (i < nr ? i : nr - 1)) * ldy + e * u;
            __m512 acc[CR_ROWS];
            float mean[CR_ROWS], rs[CR_ROWS];
            for (int i = 0; i < CR_ROWS; i++) acc[i] = _mm512_setzero_ps();
            for (long j = 0; j < u; j += 16) {
                __m512 bj = V16(be + j);
                for (int i = 0; i < CR_ROWS; i++)
                    acc[i] = _mm512_add_ps(acc[i], _mm512_add_ps(V16(yr[i] + j), bj));
            }
            for (int i = 0; i < CR_ROWS; i++) {
                mean[i] = _mm512_reduce_add_ps(acc[i]) / (float)u;
                acc[i] = _mm512_setzero_ps();
            }
            for (long j = 0; j < u; j += 16) {
                __m512 bj = V16(be + j);
                for (int i = 0; i < CR_ROWS; i++) {
                    __m512 c = _mm512_sub_ps(_mm512_add_ps(V16(yr[i] + j), bj),
                                             _mm512_set1_ps(mean[i]));
                    acc[i] = _mm512_fmadd_ps(c, c, acc[i]);
                }
            }
            for (int i = 0; i < CR_ROWS; i++)
                rs[i] = 1.0f / __builtin_sqrtf(_mm512_reduce_add_ps(acc[i]) / (float)u + eps);
            for (int i = 0; i < nr; i++) {
                long o = (e * m + r0 + i) * u;
                __m512 mv = _mm512_set1_ps(mean[i]), rv = _mm512_set1_ps(rs[i]);
                for (long j = 0; j < u; j += 16) {
                    __m512 v = _mm512_add_ps(V16(yr[i] + j), V16(be + j));
                    __m512 xh = _mm512_mul_ps(_mm512_sub_ps(v, mv), rv);
                    if (xhat) _mm512_storeu_ps(xhat + o + j, xh);
                    __m512 t = tanh_512(_mm512_fmadd_ps(xh, V16(we + j), V16(bb + j)));
                    _mm512_storeu_ps(out + o + j, t);
                }
                if (rstd) rstd[e * m + r0 + i] = rs[i];
            }
#else
            for (long r = r0; r < r0 + nr; r++) {
                const float *yr = y + r * ldy + e * u;
                float *orow = out + (e * m + r) * u;
                float *xr = xhat ? xhat + (e * m + r) * u : 0;
                float s = 0.0f, q = 0.0f;
                for (long j = 0; j < u; j++) s += yr[j] + be[j];
                float mean = s / (float)u;
                for (long j = 0; j < u; j++) {
                    float c = yr[j] + be[j] - mean;
                    q += c * c;
                }
                float rs = 1.0f / __builtin_sqrtf(q / (float)u + eps);
                for (long j = 0; j < u; j++) {
                    float xh = (yr[j] + be[j] - mean) * rs;
                    if (xr) xr[j] = xh;
                    orow[j] = tanh_f(xh * we[j] + bb[j]);
                }
                if (rstd) rstd[e * m + r] = rs;
            }
#endif
        }
    }
}

/* Its backward: g, t (the output), xhat [ne, m, u], rstd [ne, m] ->
 *   a = g (1 - t^2), gx = a lnw, gv = rstd (gx - mean_u gx - xhat mean_u(gx xhat))
 * into gy[r, e*u : (e+1)*u] (row stride ldg), and the parameter gradients summed over rows:
 * dbias[e] = sum_r gv, dlnw[e] = sum_r a xhat, dlnb[e] = sum_r a (all [ne, u], overwritten),
 * summed per block of CB_ROWS rows into work (skimo_critic_in_bwd_scratch floats) first. */
#ifdef __AVX512F__
/* g (1 - t^2): the gradient through tanh from its output t (recomputed in the second pass
 * instead of stored) */
static inline __m512 through_tanh_512(const float *g, const float *t) {
    __m512 tv = V16(t);
    return _mm512_mul_ps(V16(g), _mm512_fnmadd_ps(tv, tv, _mm512_set1_ps(1.0f)));
}
#endif

/* The row blocks whose parameter-gradient sums are added in block order (a multiple of
 * CR_ROWS), and the scratch skimo_critic_in_bwd needs for them, in floats. */
#define CB_ROWS 64
long skimo_critic_in_bwd_scratch(long m, long ne, long u) {
    return (m + CB_ROWS - 1) / CB_ROWS * 3 * ne * u;
}

void skimo_critic_in_bwd(const float *g, const float *t, const float *xhat, const float *rstd,
                         long m, long ne, long u, const float *lnw, float *gy, long ldg,
                         float *dbias, float *dlnw, float *dlnb, float *work) {
    long nb = (m + CB_ROWS - 1) / CB_ROWS, nu = ne * u;
    if (nb == 0) { /* no rows: zero gradients (work has no block to read) */
        memset(dbias, 0, (size_t)nu * sizeof(float));
        memset(dlnw, 0, (size_t)nu * sizeof(float));
        memset(dlnb, 0, (size_t)nu * sizeof(float));
        return;
    }
#pragma omp parallel for collapse(2) schedule(static) if (PAR_ON(ne * m * u))
    for (long e = 0; e < ne; e++) {
        for (long blk = 0; blk < nb; blk++) {
            const float *we = lnw + e * u;
            /* this block's partial sums: work[blk] = (dbias, dlnw, dlnb), each [ne, u] */
            float *db = work + blk * 3 * nu + e * u, *dw = db + nu, *dl = dw + nu;
            memset(db, 0, (size_t)u * sizeof(float));
            memset(dw, 0, (size_t)u * sizeof(float));
            memset(dl, 0, (size_t)u * sizeof(float));
            long r_end = min_l(m, (blk + 1) * CB_ROWS);
#ifdef __AVX512F__
            for (long r0 = blk * CB_ROWS; r0 < r_end; r0 += CR_ROWS) {
                long nr = min_l(CR_ROWS, r_end - r0);
                __m512 s1[CR_ROWS], s2[CR_ROWS];
                float m1[CR_ROWS], m2[CR_ROWS];
                for (int i = 0; i < CR_ROWS; i++) s1[i] = s2[i] = _mm512_setzero_ps();
                for (long j = 0; j < u; j += 16) {
                    __m512 wj = V16(we + j), dwj = V16(dw + j), dlj = V16(dl + j);
                    for (int i = 0; i < CR_ROWS; i++) {
                        if (i >= nr) break;
                        long o = (e * m + r0 + i) * u + j;
                        __m512 xv = V16(xhat + o), a = through_tanh_512(g + o, t + o);
                        dwj = _mm512_fmadd_ps(a, xv, dwj);
                        dlj = _mm512_add_ps(a, dlj);
                        __m512 gx = _mm512_mul_ps(a, wj);
                        s1[i] = _mm512_add_ps(s1[i], gx);
                        s2[i] = _mm512_fmadd_ps(gx, xv, s2[i]);
                    }
                    _mm512_storeu_ps(dw + j, dwj);
                    _mm512_storeu_ps(dl + j, dlj);
                }
                for (int i = 0; i < nr; i++) {
                    m1[i] = _mm512_reduce_add_ps(s1[i]) / (float)u;
                    m2[i] = _mm512_reduce_add_ps(s2[i]) / (float)u;
                }
                for (long j = 0; j < u; j += 16) {
                    __m512 wj = V16(we + j), dbj = V16(db + j);
                    for (int i = 0; i < CR_ROWS; i++) {
                        if (i >= nr) break;
                        long o = (e * m + r0 + i) * u + j;
                        __m512 xv = V16(xhat + o), a = through_tanh_512(g + o, t + o);
                        __m512 gx = _mm512_mul_ps(a, wj);
                        __m512 cgx = _mm512_sub_ps(_mm512_sub_ps(gx, _mm512_set1_ps(m1[i])),
                                                   _mm512_mul_ps(xv, _mm512_set1_ps(m2[i])));
                        __m512 gv = _mm512_mul_ps(_mm512_set1_ps(rstd[e * m + r0 + i]), cgx);
                        _mm512_storeu_ps(gy + (r0 + i) * ldg + e * u + j, gv);
                        dbj = _mm512_add_ps(gv, dbj);
                    }
                    _mm512_storeu_ps(db + j, dbj);
                }
            }
#else
            for (long r = blk * CB_ROWS; r < r_end; r++) {
                long o = (e * m + r) * u;
                const float *gr = g + o, *tr = t + o, *xr = xhat + o;
                float *gyr = gy + r * ldg + e * u;
                float rs = rstd[e * m + r];
                float s1 = 0.0f, s2 = 0.0f;
                for (long j = 0; j < u; j++) {
                    float a = gr[j] * (1.0f - tr[j] * tr[j]);
                    dw[j] += a * xr[j];
                    dl[j] += a;
                    float gx = a * we[j];
                    s1 += gx;
                    s2 += gx * xr[j];
                }
                float m1 = s1 / (float)u, m2 = s2 / (float)u;
                for (long j = 0; j < u; j++) {
                    float a = gr[j] * (1.0f - tr[j] * tr[j]);
                    float gv = rs * (a * we[j] - m1 - xr[j] * m2);
                    gyr[j] = gv;
                    db[j] += gv;
                }
            }
#endif
        }
    }
    /* the blocks' partial sums, added in block order */
    for (int k = 0; k < 3; k++) {
        float *dst = k == 0 ? dbias : (k == 1 ? dlnw : dlnb);
        memcpy(dst, work + k * nu, (size_t)nu * sizeof(float));
        for (long blk = 1; blk < nb; blk++) {
            const float *part = work + (blk * 3 + k) * nu;
#pragma omp simd
            for (long i = 0; i < nu; i++) dst[i] += part[i];
        }
    }
}

/* y[e, r, :] = ELU(y[e, r, :] + bias[e, :]) in place, e < ne, r < m, n columns (contiguous):
 * an ensemble layer's bias and activation after its bmm, one pass over the warm output. */
void skimo_bias_elu(float *y, long ne, long m, long n, const float *bias) {
#pragma omp parallel for collapse(2) schedule(static) if (PAR_ON(ne * m * n))
    for (long e = 0; e < ne; e++) {
        for (long r = 0; r < m; r++) {
            const float *be = bias + e * n;
            float *row = y + (e * m + r) * n;
#ifdef __AVX512F__
            for (long j = 0; j < n; j += 16) {
                __mmask16 mk = tail_mask(n - j);
                __m512 v = _mm512_add_ps(_mm512_maskz_loadu_ps(mk, row + j),
                                         _mm512_maskz_loadu_ps(mk, be + j));
                _mm512_mask_storeu_ps(row + j, mk, elu_512(v));
            }
#else
#pragma omp simd
            for (long j = 0; j < n; j++) {
                float v = row[j] + be[j];
                float ex = expm1_f(v < 0.0f ? v : 0.0f);
                row[j] = v <= 0.0f ? ex : v;
            }
#endif
        }
    }
}

/* ---------------------------------------------------------------------------------------------
 * Standard normals from a 64-bit key (the Monte-Carlo KL's noise, distributions.kl_noise):
 * Philox4x32-10 (Salmon et al., SC 2011: counter-based, the generator of cuRAND and JAX) and
 * the Box-Muller transform. Normal n of the stream is defined by its index alone:
 *   g = n / 64, l = n % 16, j = (n % 64) / 16, block b = 16 g + l,
 *   (r0, r1, r2, r3) = Philox4x32-10(counter (b_lo, b_hi, 0, 0), key (k_lo, k_hi)),
 *   j = 0, 1: cos / sin of the pair (r0, r1); j = 2, 3: of (r2, r3), where a pair (a, c) gives
 *   rho = sqrt(-2 ln u1), u1 = ((a >> 8) + 1) 2^-24 in (0, 1], theta = 2 pi (c >> 8) 2^-24,
 *   and the normals rho cos(theta), rho sin(theta).
 * So 16 lanes of Philox give 64 consecutive normals (four vector stores). The AVX-512 loop and
 * the plain C loop produce the same 32-bit words; their normals differ by float rounding only
 * (tests check both against a float64 reference of the same definition).
 */
#define PHILOX_M0 0xD2511F53u
#define PHILOX_M1 0xCD9E8D57u
#define PHILOX_W0 0x9E3779B9u
#define PHILOX_W1 0xBB67AE85u

static inline void philox_scalar(uint32_t c[4], uint32_t k0, uint32_t k1) {
    for (int r = 0; r < 10; r++) {
        uint64_t p0 = (uint64_t)PHILOX_M0 * c[0], p1 = (uint64_t)PHILOX_M1 * c[2];
        uint32_t h0 = (uint32_t)(p0 >> 32), l0 = (uint32_t)p0;
        uint32_t h1 = (uint32_t)(p1 >> 32), l1 = (uint32_t)p1;
        uint32_t n0 = h1 ^ c[1] ^ k0, n2 = h0 ^ c[3] ^ k1;
        c[0] = n0, c[1] = l1, c[2] = n2, c[3] = l0;
        k0 += PHILOX_W0, k1 += PHILOX_W1;
    }
}

#ifdef __AVX512F__
/* hi and lo 32 bits of a * m for 16 unsigned 32-bit lanes */
static inline void mulhilo_512(__m512i a, __m512i m, __m512i *hi, __m512i *lo) {
    __m512i even = _mm512_mul_epu32(a, m);                                         /* lanes 0,2,.. */
    __m512i odd = _mm512_mul_epu32(_mm512_srli_epi64(a, 32), _mm512_srli_epi64(m, 32)); /* 1,3,.. */
    *lo = _mm512_mask_blend_epi32(0xAAAA, even, _mm512_slli_epi64(odd, 32));
    *hi = _mm512_mask_blend_epi32(0xAAAA, _mm512_srli_epi64(even, 32), odd);
}

static inline void philox_512(__m512i c[4], uint32_t k0, uint32_t k1) {
    const __m512i m0 = _mm512_set1_epi32((int)PHILOX_M0), m1 = _mm512_set1_epi32((int)PHILOX_M1);
    for (int r = 0; r < 10; r++) {
        __m512i h0, l0, h1, l1;
        mulhilo_512(c[0], m0, &h0, &l0);
        mulhilo_512(c[2], m1, &h1, &l1);
        __m512i n0 = _mm512_xor_si512(_mm512_xor_si512(h1, c[1]), _mm512_set1_epi32((int)k0));
        __m512i n2 = _mm512_xor_si512(_mm512_xor_si512(h0, c[3]), _mm512_set1_epi32((int)k1));
        c[0] = n0, c[1] = l1, c[2] = n2, c[3] = l0;
        k0 += PHILOX_W0, k1 += PHILOX_W1;
    }
}

/* log(w) for w in (0, 1] (normal floats): w = 2^e m, m in [sqrt(1/2), sqrt(2)) */
static inline __m512 log_512(__m512 w) {
    const __m512 one = _mm512_set1_ps(1.0f);
    __m512 e = _mm512_getexp_ps(w);
    __m512 m = _mm512_getmant_ps(w, _MM_MANT_NORM_1_2, _MM_MANT_SIGN_zero);
    __mmask16 big = _mm512_cmp_ps_mask(m, _mm512_set1_ps(1.41421356f), _CMP_GT_OQ);
    m = _mm512_mask_mul_ps(m, big, m, _mm512_set1_ps(0.5f));
    e = _mm512_mask_add_ps(e, big, e, one);
    __m512 f = _mm512_sub_ps(m, one);
    __m512 s = _mm512_div_ps(f, _mm512_add_ps(f, _mm512_set1_ps(2.0f)));
    __m512 z = _mm512_mul_ps(s, s);
    __m512 r = _mm512_set1_ps(2.0f / 9.0f);
    r = _mm512_fmadd_ps(r, z, _mm512_set1_ps(2.0f / 7.0f));
    r = _mm512_fmadd_ps(r, z, _mm512_set1_ps(2.0f / 5.0f));
    r = _mm512_fmadd_ps(r, z, _mm512_set1_ps(2.0f / 3.0f));
    r = _mm512_mul_ps(r, z);
    __m512 logm = _mm512_fnmadd_ps(s, _mm512_sub_ps(f, r), f);
    return _mm512_fmadd_ps(e, _mm512_set1_ps(LN2_HI), _mm512_fmadd_ps(e, _mm512_set1_ps(LN2_LO), logm));
}

/* sin and cos of t = 2 pi u, u in [0, 1): quadrant q = round(4u), x = 2 pi (u - q/4) in
 * [-pi/4, pi/4] (u - q/4 is exact), Taylor polynomials (sin to x^11, cos to x^12: truncation
 * below 2e-10), then the quadrant's rotation. */
static inline void sincos2pi_512(__m512 u, __m512 *sn, __m512 *cs) {
    __m512 q = _mm512_roundscale_ps(_mm512_mul_ps(u, _mm512_set1_ps(4.0f)),
                                    _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m512 x = _mm512_mul_ps(_mm512_fnmadd_ps(q, _mm512_set1_ps(0.25f), u),
                             _mm512_set1_ps(6.28318530717958648f));
    __m512 z = _mm512_mul_ps(x, x);
    __m512 ps = _mm512_set1_ps(-1.0f / 39916800.0f);
    ps = _mm512_fmadd_ps(ps, z, _mm512_set1_ps(1.0f / 362880.0f));
    ps = _mm512_fmadd_ps(ps, z, _mm512_set1_ps(-1.0f / 5040.0f));
    ps = _mm512_fmadd_ps(ps, z, _mm512_set1_ps(1.0f / 120.0f));
    ps = _mm512_fmadd_ps(ps, z, _mm512_set1_ps(-1.0f / 6.0f));
    __m512 s = _mm512_fmadd_ps(_mm512_mul_ps(ps, z), x, x);
    __m512 pc = _mm512_set1_ps(1.0f / 479001600.0f);
    pc = _mm512_fmadd_ps(pc, z, _mm512_set1_ps(-1.0f / 3628800.0f));
    pc = _mm512_fmadd_ps(pc, z, _mm512_set1_ps(1.0f / 40320.0f));
    pc = _mm512_fmadd_ps(pc, z, _mm512_set1_ps(-1.0f / 720.0f));
    pc = _mm512_fmadd_ps(pc, z, _mm512_set1_ps(1.0f / 24.0f));
    pc = _mm512_fmadd_ps(pc, z, _mm512_set1_ps(-0.5f));
    __m512 c = _mm512_fmadd_ps(pc, z, _mm512_set1_ps(1.0f));
    __m512i qi = _mm512_and_si512(_mm512_cvtps_epi32(q), _mm512_set1_epi32(3));
    __mmask16 swap = _mm512_test_epi32_mask(qi, _mm512_set1_epi32(1));          /* q = 1, 3 */
    __mmask16 neg_s = _mm512_cmpge_epi32_mask(qi, _mm512_set1_epi32(2));       /* q = 2, 3 */
    __mmask16 neg_c = _mm512_cmpeq_epi32_mask(qi, _mm512_set1_epi32(1)) |
                      _mm512_cmpeq_epi32_mask(qi, _mm512_set1_epi32(2));       /* q = 1, 2 */
    __m512 s2 = _mm512_mask_blend_ps(swap, s, c), c2 = _mm512_mask_blend_ps(swap, c, s);
    const __m512 sign = _mm512_set1_ps(-0.0f);
    *sn = _mm512_mask_xor_ps(s2, neg_s, s2, sign);
    *cs = _mm512_mask_xor_ps(c2, neg_c, c2, sign);
}

static inline void box_muller_512(__m512i a, __m512i c, __m512 *z0, __m512 *z1) {
    const __m512 scale = _mm512_set1_ps(5.9604644775390625e-08f); /* 2^-24 */
    __m512 u1 = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_add_epi32(_mm512_srli_epi32(a, 8),
                                                                  _mm512_set1_epi32(1))), scale);
    __m512 u2 = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_srli_epi32(c, 8)), scale);
    __m512 rho = _mm512_sqrt_ps(_mm512_mul_ps(_mm512_set1_ps(-2.0f), log_512(u1)));
    __m512 sn, cs;
    sincos2pi_512(u2, &sn, &cs);
    *z0 = _mm512_mul_ps(rho, cs);
    *z1 = _mm512_mul_ps(rho, sn);
}
#endif

static inline void box_muller_scalar(uint32_t a, uint32_t c, float *z0, float *z1) {
    float u1 = (float)((a >> 8) + 1u) * 5.9604644775390625e-08f;
    float u2 = (float)(c >> 8) * 5.9604644775390625e-08f;
    float rho = sqrtf(-2.0f * logf(u1));
    float t = 6.28318530717958648f * u2;
    *z0 = rho * cosf(t);
    *z1 = rho * sinf(t);
}

/* out[0..n) = the normals 0..n-1 of key (k0 = low 32 bits, k1 = high) */
void skimo_kl_normal(uint32_t k0, uint32_t k1, long n, float *out) {
    long ng = (n + 63) / 64;
#pragma omp parallel for schedule(static) if (PAR_ON(n))
    for (long g = 0; g < ng; g++) {
        long left = n - g * 64;
#ifdef __AVX512F__
        uint64_t b0 = (uint64_t)g * 16;
        __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        __m512i c[4];
        /* counter (b_lo, b_hi, 0, 0) with b = b0 + lane; b0 is a multiple of 16 */
        c[0] = _mm512_add_epi32(_mm512_set1_epi32((int)(uint32_t)b0), lane);
        c[1] = _mm512_set1_epi32((int)(uint32_t)(b0 >> 32));
        c[2] = _mm512_setzero_si512();
        c[3] = _mm512_setzero_si512();
        philox_512(c, k0, k1);
        __m512 z[4];
        box_muller_512(c[0], c[1], &z[0], &z[1]);
        box_muller_512(c[2], c[3], &z[2], &z[3]);
        for (int j = 0; j < 4; j++) {
            long off = left - 16 * j;
            if (off <= 0) break;
            _mm512_mask_storeu_ps(out + g * 64 + 16 * j, tail_mask(off), z[j]);
        }
#else
        for (int l = 0; l < 16; l++) {
            uint64_t b = (uint64_t)g * 16 + (uint64_t)l;
            uint32_t c[4] = {(uint32_t)b, (uint32_t)(b >> 32), 0u, 0u};
            philox_scalar(c, k0, k1);
            float z[4];
            box_muller_scalar(c[0], c[1], &z[0], &z[1]);
            box_muller_scalar(c[2], c[3], &z[2], &z[3]);
            for (int j = 0; j < 4; j++) {
                long idx = 16 * j + l;
                if (idx < left) out[g * 64 + idx] = z[j];
            }
        }
#endif
    }
}
