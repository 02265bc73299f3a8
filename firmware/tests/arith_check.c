/* Exercises edgevio_arith.h on pseudo-random (x, M, shift) triples that tests/test_firmware_arith.py
 * regenerates in numpy (splitmix64, same derivation) and checks against edgevio/refint/arith.py.
 * Prints one FNV-1a hash per block of results, so a mismatch is narrowed to a block.
 * Usage: arith_check N_TRIPLES BLOCK SEED (defaults 100000 1000 1). */
#include <stdio.h>
#include <stdlib.h>

#include "board.h"
#include "edgevio_arith.h"
#include "edgevio_mve.h"

static uint64_t splitmix(uint64_t k, uint64_t seed)
{
    uint64_t z = seed + k * 0x9E3779B97F4A7C15ull;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

/* two's-complement reinterpretation without implementation-defined conversion */
static int64_t as_int32(uint64_t u)
{
    u &= 0xFFFFFFFFull;
    return u >= 0x80000000ull ? (int64_t)u - 0x100000000ll : (int64_t)u;
}

static const int64_t x_extremes[8] = {INT32_MIN, INT32_MAX, 0, -1, 1, INT32_MIN + 1, 1073741824, -1073741824};
static const int32_t m_extremes[4] = {0, 1073741824, INT32_MAX, 1};
static const int32_t s_extremes[8] = {-31, 30, 0, -1, 1, 29, -30, 0};

static int64_t gen_x(uint64_t r, int wide)
{
    switch (r & 7u) {
    case 4: return ev_asr64(as_int32(r >> 32), 20);
    case 5: return x_extremes[(r >> 3) & 7u];
    case 6: return wide ? 2 * as_int32(r >> 32) : as_int32(r >> 32);
    case 7: return as_int32(r >> 32) % 32768;
    default: return as_int32(r >> 32);
    }
}

static int32_t gen_m(uint64_t r)
{
    switch (r & 3u) {
    case 2: return (int32_t)((r >> 32) & 0x7FFFFFFFu);
    case 3: return m_extremes[(r >> 3) & 3u];
    default: return (int32_t)(0x40000000u + ((r >> 32) & 0x3FFFFFFFu));
    }
}

static int32_t gen_s(uint64_t r)
{
    if ((r & 3u) == 3u) {
        return s_extremes[(r >> 3) & 7u];
    }
    return (int32_t)((r >> 32) % 62u) - 31;
}

int main(int argc, char **argv)
{
    long n = argc > 1 ? atol(argv[1]) : 100000L;
    long block = argc > 2 ? atol(argv[2]) : 1000L;
    uint64_t seed = argc > 3 ? (uint64_t)atol(argv[3]) : 1u;
    int mode;
    ev_board_init();
    for (mode = 0; mode < 2; ++mode) {
        uint64_t h = 0xCBF29CE484222325ull;
        long i;
        for (i = 0; i < n; ++i) {
            const uint64_t k = (uint64_t)i * 3u;
            const int64_t x = gen_x(splitmix(k + 1u, seed), mode == EV_ROUND_DOUBLE);
            const int32_t m = gen_m(splitmix(k + 2u, seed));
            const int32_t s = gen_s(splitmix(k + 3u, seed));
            const int32_t r = ev_requant(x, m, s, mode);
            h = (h ^ (uint64_t)(uint32_t)r) * 0x100000001B3ull;
            if ((i + 1) % block == 0 || i + 1 == n) {
                printf("H %d %ld %08lx%08lx\n", mode, i / block, (unsigned long)(h >> 32), (unsigned long)(h & 0xFFFFFFFFu));
                h = 0xCBF29CE484222325ull;
            }
        }
    }
#ifdef EV_HAVE_MVE
    /* mode 2: the Helium double rounding (edgevio_mve.h), four lanes at a time, on the
     * "double" triples with x saturated to int32 (vector accumulators are int32) */
    {
        uint64_t h = 0xCBF29CE484222325ull;
        long i;
        int32_t xs[4], ms[4], ss[4], rs[4];
        int j;
        for (i = 0; i < n; i += 4) {
            for (j = 0; j < 4; ++j) {
                const uint64_t k = (uint64_t)(i + j) * 3u;
                xs[j] = ev_sat32(gen_x(splitmix(k + 1u, seed), 1));
                ms[j] = gen_m(splitmix(k + 2u, seed));
                ss[j] = gen_s(splitmix(k + 3u, seed));
            }
            vst1q_s32(rs, ev_requant_double_mve(vld1q_s32(xs), vld1q_s32(ms), vld1q_s32(ss)));
            for (j = 0; j < 4 && i + j < n; ++j) {
                h = (h ^ (uint64_t)(uint32_t)rs[j]) * 0x100000001B3ull;
                if ((i + j + 1) % block == 0 || i + j + 1 == n) {
                    printf("H 2 %ld %08lx%08lx\n", (i + j) / block, (unsigned long)(h >> 32), (unsigned long)(h & 0xFFFFFFFFu));
                    h = 0xCBF29CE484222325ull;
                }
            }
        }
    }
#endif
    printf("DONE %ld\n", n);
    return 0;
}
