// Tile-based CPU Gaussian rasterizer with a hand-written backward (gsplat "classic" rules),
// plus the fused projection and tile binning of project.h.
//
// Gaussian-major per 16x16 tile: each tile walks its depth-sorted Gaussian list and updates
// only the pixels inside that Gaussian's screen box, skipping pixels that already stopped; the
// tile ends early once every pixel has stopped. The backward walks the same list back to
// front and recovers each pixel's transmittance by division (kept in double so that dividing
// by (1 - alpha) down from T ~ 1e-4 stays accurate). Projection, SH and binning are done in
// project.h (the caller may instead supply PyTorch-made tile lists). Within a Gaussian's box
// only each row's span of the sigma_skip ellipse is visited (solved per row).
//
// The rasterizer runs its tiles on `n_threads` threads of its own (project.h's for_each_item,
// not torch's pool: it gives the same bits at any count, so it may use every core where torch
// runs at one thread). The backward stores the gradients of each (tile, Gaussian) entry that
// reaches a pixel (the front of each tile's list) and sums them per Gaussian afterwards in the
// order one thread would have added them, tile by tile and back to front.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <memory>
#include <vector>
#if defined(__AVX2__)
#include <immintrin.h>
#endif

#include "project.h"

namespace {

using gscd_proj::for_each_item;

constexpr float kAlphaThreshold = 1.0f / 255.0f;
constexpr float kAlphaMax = 0.999f;
constexpr double kTMin = 1e-4;

struct Tile {
  int x0, y0, w, h;  // pixel origin and size (clipped to the image)
};

inline Tile tile_rect(int64_t tile, int tiles_x, int ts, int W, int H) {
  Tile t;
  t.x0 = int(tile % tiles_x) * ts;
  t.y0 = int(tile / tiles_x) * ts;
  t.w = std::min(ts, W - t.x0);
  t.h = std::min(ts, H - t.y0);
  return t;
}

// exp(-s) to ~2e-7 relative error: round-to-nearest range reduction and a degree-6 Taylor
// polynomial of 2^f on [-0.5, 0.5], without branches or libm calls so that loops over it
// vectorise (round-to-nearest by the 1.5 * 2^23 trick; -O3 does not
// reassociate it). Valid for the s >= 0 that matter; s is clamped to [0, 87].
inline float exp_neg(float s) {
  const float x = std::min(0.0f, std::max(-s, -87.0f));
  const float t = x * 1.44269504088896341f;
  const float n = (t + 12582912.0f) - 12582912.0f;
  const float f = (t - n) * 0.693147180559945309f;
  const float p = 1.0f + f * (1.0f + f * (0.5f + f * (1.66666667e-1f + f * (4.16666667e-2f +
                  f * (8.33333333e-3f + f * 1.38888889e-3f)))));
  const int32_t bits = (int32_t(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return p * scale;
}

constexpr int kLanes = 16;  // a row span never exceeds the tile width

// Alphas of the pixels lo .. lo+15 of a row (0 where the pixel is skipped: sigma < 0, sigma
// beyond skip, alpha < 1/255) and exp(-sigma), for a fixed 16 lanes (AVX2 when built with
// it; gcc does not auto-vectorise this loop). Forward and backward call this same code, so
// both see bit-identical alphas.
#if defined(__AVX2__) && defined(__FMA__)
inline void row_alphas(float mx, int lo, float dy, float ca, float cb, float cc, float op,
                       float skip, float* al, float* vis) {
  const __m256 qy = _mm256_set1_ps(0.5f * cc * dy * dy), by = _mm256_set1_ps(cb * dy);
  const __m256 ha = _mm256_set1_ps(0.5f * ca), vmx = _mm256_set1_ps(mx);
  const __m256 vop = _mm256_set1_ps(op), vskip = _mm256_set1_ps(skip);
  const __m256 zero = _mm256_setzero_ps(), magic = _mm256_set1_ps(12582912.0f);
  const __m256 centres = _mm256_setr_ps(0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f);
  for (int h = 0; h < kLanes; h += 8) {
    const __m256 dx = _mm256_sub_ps(vmx, _mm256_add_ps(_mm256_set1_ps(float(lo + h)), centres));
    const __m256 sigma = _mm256_add_ps(_mm256_mul_ps(_mm256_add_ps(_mm256_mul_ps(ha, dx), by), dx), qy);
    const __m256 x = _mm256_min_ps(zero, _mm256_max_ps(_mm256_sub_ps(zero, sigma), _mm256_set1_ps(-87.0f)));
    const __m256 t = _mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f));
    const __m256 n = _mm256_sub_ps(_mm256_add_ps(t, magic), magic);
    const __m256 f = _mm256_mul_ps(_mm256_sub_ps(t, n), _mm256_set1_ps(0.693147180559945309f));
    __m256 p = _mm256_set1_ps(1.38888889e-3f);
    p = _mm256_add_ps(_mm256_mul_ps(p, f), _mm256_set1_ps(8.33333333e-3f));
    p = _mm256_add_ps(_mm256_mul_ps(p, f), _mm256_set1_ps(4.16666667e-2f));
    p = _mm256_add_ps(_mm256_mul_ps(p, f), _mm256_set1_ps(1.66666667e-1f));
    p = _mm256_add_ps(_mm256_mul_ps(p, f), _mm256_set1_ps(0.5f));
    p = _mm256_add_ps(_mm256_mul_ps(p, f), _mm256_set1_ps(1.0f));
    p = _mm256_add_ps(_mm256_mul_ps(p, f), _mm256_set1_ps(1.0f));
    const __m256i bits = _mm256_slli_epi32(
        _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
    const __m256 v = _mm256_mul_ps(p, _mm256_castsi256_ps(bits));
    const __m256 a = _mm256_min_ps(_mm256_mul_ps(vop, v), _mm256_set1_ps(kAlphaMax));
    const __m256 ok = _mm256_and_ps(
        _mm256_and_ps(_mm256_cmp_ps(sigma, zero, _CMP_GE_OQ), _mm256_cmp_ps(sigma, vskip, _CMP_LE_OQ)),
        _mm256_cmp_ps(a, _mm256_set1_ps(kAlphaThreshold), _CMP_GE_OQ));
    _mm256_storeu_ps(al + h, _mm256_and_ps(ok, a));
    _mm256_storeu_ps(vis + h, v);
  }
}
#else
inline void row_alphas(float mx, int lo, float dy, float ca, float cb, float cc, float op,
                       float skip, float* al, float* vis) {
  const float qy = 0.5f * cc * dy * dy, by = cb * dy, ha = 0.5f * ca;
  for (int i = 0; i < kLanes; ++i) {
    const float dx = mx - (float(lo + i) + 0.5f);
    const float sigma = (ha * dx + by) * dx + qy;
    const float v = exp_neg(sigma);
    const float a = std::min(kAlphaMax, op * v);
    const bool ok = sigma >= 0.f && sigma <= skip && a >= kAlphaThreshold;
    al[i] = ok ? a : 0.f;
    vis[i] = v;
  }
}
#endif

// Pixel index range [lo, hi] (inclusive) whose centres p + 0.5 lie within m +- r, widened by
// one pixel against rounding, clipped to [a, b].
inline void box_range(float m, float r, int a, int b, int& lo, int& hi) {
  lo = std::max(a, int(std::ceil(m - r - 0.5f)) - 1);
  hi = std::min(b, int(std::floor(m + r - 0.5f)) + 1);
}


// Pixel columns [lo, hi] of row offset dy whose sigma can be <= s (s has a margin, so the
// exact per-pixel test decides), widened by one pixel; lo > hi when the row misses.
inline void row_span(float mx, float dy, float ca, float cb, float cc, float s, int& lo, int& hi) {
  const double disc = (double(cb) * cb - double(ca) * cc) * dy * dy + 2.0 * ca * s;
  if (!(ca > 0.f)) return;  // keep the box (degenerate conic)
  if (disc < 0) { lo = 1; hi = 0; return; }
  const double r = std::sqrt(disc), c0 = -double(cb) * dy;
  const double dx_lo = (c0 - r) / ca, dx_hi = (c0 + r) / ca;
  lo = std::max(lo, int(std::ceil(mx - 0.5 - dx_hi)) - 1);
  hi = std::min(hi, int(std::floor(mx - 0.5 - dx_lo)) + 1);
}

template <int D>
void forward_impl(const float* means2d, const float* conics, const float* colors, const float* opac,
                  const int32_t* radii, const int64_t* offsets, const int64_t* ids, int64_t C,
                  int64_t N, int W, int H, int ts, float* out, float* out_alpha, double* t_final,
                  int32_t* last_ids, int n_threads) {
  const int tiles_x = (W + ts - 1) / ts, tiles_y = (H + ts - 1) / ts;
  const int64_t n_tiles = int64_t(tiles_x) * tiles_y;
  for_each_item(C * n_tiles, n_threads, [&]() {  // one thread's scratch, reused tile after tile
    return [&, T = std::vector<double>(ts * ts), acc = std::vector<float>(ts * ts * D),
            last = std::vector<int32_t>(ts * ts), done = std::vector<char>(ts * ts)](int64_t ct) mutable {
      alignas(64) float al[kLanes], vis[kLanes];
      const int64_t c = ct / n_tiles;
      const Tile t = tile_rect(ct % n_tiles, tiles_x, ts, W, H);
      const int npix = t.w * t.h;
      std::fill(T.begin(), T.end(), 1.0);
      std::fill(acc.begin(), acc.end(), 0.0f);
      std::fill(last.begin(), last.end(), 0);
      std::fill(done.begin(), done.end(), 0);
      int n_done = 0;
      const int64_t start = offsets[ct], stop = offsets[ct + 1];
      for (int64_t k = start; k < stop && n_done < npix; ++k) {
        const int64_t cg = c * N + ids[k];
        const float mx = means2d[cg * 2], my = means2d[cg * 2 + 1];
        const float ca = conics[cg * 3], cb = conics[cg * 3 + 1], cc = conics[cg * 3 + 2];
        const float op = opac[cg];
        const float* col = colors + cg * D;
        // Beyond this sigma the alpha is surely below the threshold: skip the exp. The margin
        // keeps the decision identical to evaluating alpha.
        const float sigma_skip = std::log(std::max(op, 1e-30f) * 255.0f) + 1e-3f;
        int px0, px1, py0, py1;
        box_range(mx, float(radii[cg * 2]), t.x0, t.x0 + t.w - 1, px0, px1);
        box_range(my, float(radii[cg * 2 + 1]), t.y0, t.y0 + t.h - 1, py0, py1);
        for (int py = py0; py <= py1; ++py) {
          const float dy = my - (py + 0.5f);
          int lo = px0, hi = px1;
          row_span(mx, dy, ca, cb, cc, sigma_skip, lo, hi);
          if (lo > hi) continue;
          row_alphas(mx, lo, dy, ca, cb, cc, op, sigma_skip, al, vis);
          const int rowp = (py - t.y0) * t.w - t.x0 + lo;
          for (int i = 0; i <= hi - lo; ++i) {
            const float alpha = al[i];
            const int p = rowp + i;
            if (alpha == 0.f || done[p]) continue;
            const double next_T = T[p] * (1.0 - alpha);
            if (next_T <= kTMin) {  // exclusive stop, as in gsplat
              done[p] = 1;
              ++n_done;
              continue;
            }
            const float w = float(alpha * T[p]);
            float* a = acc.data() + p * D;
            for (int d = 0; d < D; ++d) a[d] += w * col[d];
            T[p] = next_T;
            last[p] = int32_t(k - start + 1);
          }
        }
      }
      for (int y = 0; y < t.h; ++y) {
        for (int x = 0; x < t.w; ++x) {
          const int p = y * t.w + x;
          const int64_t pix = (c * H + t.y0 + y) * W + t.x0 + x;
          for (int d = 0; d < D; ++d) out[pix * D + d] = acc[p * D + d];
          out_alpha[pix] = float(1.0 - T[p]);
          t_final[pix] = T[p];
          last_ids[pix] = last[p];
        }
      }
    };
  });
}

template <int D>
void backward_impl(const float* means2d, const float* conics, const float* colors,
                   const float* opac, const int32_t* radii, const int64_t* offsets,
                   const int64_t* ids, int64_t C, int64_t N, int W, int H, int ts,
                   const double* t_final, const int32_t* last_ids, const float* v_out,
                   const float* v_out_alpha, float* v_means2d, float* v_conics, float* v_colors,
                   float* v_opac, int n_threads) {
  const int tiles_x = (W + ts - 1) / ts, tiles_y = (H + ts - 1) / ts;
  const int64_t n_tiles = int64_t(tiles_x) * tiles_y;
  // Per tile, how many of its list's entries reach a pixel (the front ones: the rest get no
  // gradient), and where their gradients (means2d 2, conic 3, opacity 1, colours D) start in
  // `grad`, which holds only those entries.
  constexpr int S = 6 + D;
  std::vector<int32_t> tile_last(C * n_tiles, 0);
  std::vector<int64_t> grad_start(C * n_tiles + 1, 0);
  for (int64_t ct = 0; ct < C * n_tiles; ++ct) {
    const int64_t c = ct / n_tiles;
    const Tile t = tile_rect(ct % n_tiles, tiles_x, ts, W, H);
    int32_t max_last = 0;
    for (int y = 0; y < t.h; ++y)
      for (int x = 0; x < t.w; ++x) max_last = std::max(max_last, last_ids[(c * H + t.y0 + y) * W + t.x0 + x]);
    tile_last[ct] = max_last;
    grad_start[ct + 1] = grad_start[ct] + max_last;
  }
  std::unique_ptr<float[]> grad(new float[std::max<int64_t>(grad_start[C * n_tiles], 1) * S]);
  for_each_item(C * n_tiles, n_threads, [&]() {  // one thread's scratch, reused tile after tile
    return [&, T = std::vector<double>(ts * ts), Tf = std::vector<double>(ts * ts),
            buf = std::vector<double>(ts * ts * D), vr = std::vector<float>(ts * ts * D),
            va = std::vector<float>(ts * ts), last = std::vector<int32_t>(ts * ts)](int64_t ct) mutable {
      alignas(64) float al[kLanes], vis_row[kLanes];
      const int64_t c = ct / n_tiles;
      const Tile t = tile_rect(ct % n_tiles, tiles_x, ts, W, H);
      const int32_t max_last = tile_last[ct];
      for (int y = 0; y < t.h; ++y) {
        for (int x = 0; x < t.w; ++x) {
          const int p = y * t.w + x;
          const int64_t pix = (c * H + t.y0 + y) * W + t.x0 + x;
          T[p] = Tf[p] = t_final[pix];
          last[p] = last_ids[pix];
          va[p] = v_out_alpha[pix];
          for (int d = 0; d < D; ++d) {
            vr[p * D + d] = v_out[pix * D + d];
            buf[p * D + d] = 0.0;
          }
        }
      }
      const int64_t start = offsets[ct];
      for (int64_t k = start + max_last - 1; k >= start; --k) {
        const int32_t rank = int32_t(k - start);
        const int64_t cg = c * N + ids[k];
        const float mx = means2d[cg * 2], my = means2d[cg * 2 + 1];
        const float ca = conics[cg * 3], cb = conics[cg * 3 + 1], cc = conics[cg * 3 + 2];
        const float op = opac[cg];
        const float* col = colors + cg * D;
        const float sigma_skip = std::log(std::max(op, 1e-30f) * 255.0f) + 1e-3f;
        int px0, px1, py0, py1;
        box_range(mx, float(radii[cg * 2]), t.x0, t.x0 + t.w - 1, px0, px1);
        box_range(my, float(radii[cg * 2 + 1]), t.y0, t.y0 + t.h - 1, py0, py1);
        double g_mx = 0, g_my = 0, g_ca = 0, g_cb = 0, g_cc = 0, g_op = 0, g_col[D] = {};
        for (int py = py0; py <= py1; ++py) {
          const float dy = my - (py + 0.5f);
          int lo = px0, hi = px1;
          row_span(mx, dy, ca, cb, cc, sigma_skip, lo, hi);
          if (lo > hi) continue;
          row_alphas(mx, lo, dy, ca, cb, cc, op, sigma_skip, al, vis_row);
          const int rowp = (py - t.y0) * t.w - t.x0 + lo;
          for (int i = 0; i <= hi - lo; ++i) {
            const float alpha = al[i];
            const int p = rowp + i;
            if (alpha == 0.f || rank >= last[p]) continue;
            const float dx = mx - (float(lo + i) + 0.5f);
            const float vis = vis_row[i];
            const float raw = op * vis;
            const double ra = 1.0 / (1.0 - alpha);
            T[p] *= ra;  // transmittance in front of this Gaussian
            const double fac = alpha * T[p];
            double v_alpha = 0.0;
            for (int d = 0; d < D; ++d) {
              g_col[d] += fac * vr[p * D + d];
              v_alpha += (col[d] * T[p] - buf[p * D + d] * ra) * vr[p * D + d];
              buf[p * D + d] += col[d] * fac;
            }
            v_alpha += Tf[p] * ra * va[p];
            if (raw <= kAlphaMax) {  // the clamp has zero gradient
              const double v_sigma = -raw * v_alpha;
              g_ca += 0.5 * v_sigma * dx * dx;
              g_cb += v_sigma * dx * dy;
              g_cc += 0.5 * v_sigma * dy * dy;
              g_mx += v_sigma * (ca * dx + cb * dy);
              g_my += v_sigma * (cb * dx + cc * dy);
              g_op += vis * v_alpha;
            }
          }
        }
        float* g = grad.get() + (grad_start[ct] + k - start) * S;
        g[0] = float(g_mx);
        g[1] = float(g_my);
        g[2] = float(g_ca);
        g[3] = float(g_cb);
        g[4] = float(g_cc);
        g[5] = float(g_op);
        for (int d = 0; d < D; ++d) g[6 + d] = float(g_col[d]);
      }
    };
  });
  // Sums in the order of one thread walking the tiles: the same float additions, the same bits.
  for (int64_t ct = 0; ct < C * n_tiles; ++ct) {
    const int64_t c = ct / n_tiles, start = offsets[ct];
    for (int64_t k = start + tile_last[ct] - 1; k >= start; --k) {
      const int64_t cg = c * N + ids[k];
      const float* g = grad.get() + (grad_start[ct] + k - start) * S;
      v_means2d[cg * 2] += g[0];
      v_means2d[cg * 2 + 1] += g[1];
      v_conics[cg * 3] += g[2];
      v_conics[cg * 3 + 1] += g[3];
      v_conics[cg * 3 + 2] += g[4];
      v_opac[cg] += g[5];
      for (int d = 0; d < D; ++d) v_colors[cg * D + d] += g[6 + d];
    }
  }
}

void check(const torch::Tensor& x, const char* name, torch::ScalarType dtype) {
  TORCH_CHECK(x.device().is_cpu(), name, ": expected a CPU tensor");
  TORCH_CHECK(x.scalar_type() == dtype, name, ": wrong dtype ", x.scalar_type());
  TORCH_CHECK(x.is_contiguous(), name, ": expected a contiguous tensor");
}

#define DISPATCH_D(D, ...)                                                    \
  switch (D) {                                                                \
    case 1: { constexpr int kD = 1; __VA_ARGS__; break; }                     \
    case 2: { constexpr int kD = 2; __VA_ARGS__; break; }                     \
    case 3: { constexpr int kD = 3; __VA_ARGS__; break; }                     \
    case 4: { constexpr int kD = 4; __VA_ARGS__; break; }                     \
    default: TORCH_CHECK(false, "colors: 1 to 4 channels supported, got ", D); \
  }

std::vector<torch::Tensor> rasterize_fwd(torch::Tensor means2d, torch::Tensor conics,
                                         torch::Tensor colors, torch::Tensor opac,
                                         torch::Tensor radii, torch::Tensor offsets,
                                         torch::Tensor ids, int64_t W, int64_t H, int64_t ts,
                                         int64_t n_threads) {
  check(means2d, "means2d", torch::kFloat32);
  check(conics, "conics", torch::kFloat32);
  check(colors, "colors", torch::kFloat32);
  check(opac, "opacities", torch::kFloat32);
  check(radii, "radii", torch::kInt32);
  check(offsets, "tile_offsets", torch::kInt64);
  check(ids, "flat_ids", torch::kInt64);
  TORCH_CHECK(ts <= kLanes, "tile size: at most ", kLanes, ", got ", ts);
  const int64_t C = colors.size(0), N = colors.size(1), D = colors.size(2);
  auto out = torch::zeros({C, H, W, D}, colors.options());
  auto out_alpha = torch::zeros({C, H, W, 1}, colors.options());
  auto t_final = torch::ones({C, H, W}, colors.options().dtype(torch::kFloat64));
  auto last = torch::zeros({C, H, W}, colors.options().dtype(torch::kInt32));
  DISPATCH_D(D, forward_impl<kD>(means2d.data_ptr<float>(), conics.data_ptr<float>(),
                                 colors.data_ptr<float>(), opac.data_ptr<float>(),
                                 radii.data_ptr<int32_t>(), offsets.data_ptr<int64_t>(),
                                 ids.data_ptr<int64_t>(), C, N, int(W), int(H), int(ts),
                                 out.data_ptr<float>(), out_alpha.data_ptr<float>(),
                                 t_final.data_ptr<double>(), last.data_ptr<int32_t>(), int(n_threads)));
  return {out, out_alpha, t_final, last};
}

std::vector<torch::Tensor> rasterize_bwd(torch::Tensor means2d, torch::Tensor conics,
                                         torch::Tensor colors, torch::Tensor opac,
                                         torch::Tensor radii, torch::Tensor offsets,
                                         torch::Tensor ids, int64_t W, int64_t H, int64_t ts,
                                         torch::Tensor t_final, torch::Tensor last,
                                         torch::Tensor v_out, torch::Tensor v_out_alpha,
                                         int64_t n_threads) {
  check(t_final, "t_final", torch::kFloat64);
  check(last, "last_ids", torch::kInt32);
  check(v_out, "grad colors", torch::kFloat32);
  check(v_out_alpha, "grad alphas", torch::kFloat32);
  const int64_t C = colors.size(0), N = colors.size(1), D = colors.size(2);
  auto v_means2d = torch::zeros_like(means2d);
  auto v_conics = torch::zeros_like(conics);
  auto v_colors = torch::zeros_like(colors);
  auto v_opac = torch::zeros_like(opac);
  DISPATCH_D(D, backward_impl<kD>(
      means2d.data_ptr<float>(), conics.data_ptr<float>(), colors.data_ptr<float>(),
      opac.data_ptr<float>(), radii.data_ptr<int32_t>(), offsets.data_ptr<int64_t>(),
      ids.data_ptr<int64_t>(), C, N, int(W), int(H), int(ts), t_final.data_ptr<double>(),
      last.data_ptr<int32_t>(), v_out.data_ptr<float>(), v_out_alpha.data_ptr<float>(),
      v_means2d.data_ptr<float>(), v_conics.data_ptr<float>(), v_colors.data_ptr<float>(),
      v_opac.data_ptr<float>(), int(n_threads)));
  return {v_means2d, v_conics, v_colors, v_opac};
}

std::vector<torch::Tensor> project_fwd(torch::Tensor means, torch::Tensor quats,
                                       torch::Tensor scales, torch::Tensor opac,
                                       torch::Tensor viewmats, torch::Tensor Ks, int64_t W,
                                       int64_t H, double near, double far, double eps2d,
                                       int64_t n_threads) {
  check(means, "means", torch::kFloat32);
  check(quats, "quats", torch::kFloat32);
  check(scales, "scales", torch::kFloat32);
  check(opac, "opacities", torch::kFloat32);
  check(viewmats, "viewmats", torch::kFloat32);
  check(Ks, "Ks", torch::kFloat32);
  const int64_t C = viewmats.size(0), N = means.size(0);
  auto means2d = torch::empty({C, N, 2}, means.options());
  auto conics = torch::empty({C, N, 3}, means.options());
  auto depths = torch::empty({C, N}, means.options());
  auto radii = torch::empty({C, N, 2}, means.options().dtype(torch::kInt32));
  gscd_proj::project_fwd(means.data_ptr<float>(), quats.data_ptr<float>(),
                         scales.data_ptr<float>(), opac.data_ptr<float>(),
                         viewmats.data_ptr<float>(), Ks.data_ptr<float>(), C, N, int(W), int(H),
                         near, far, eps2d, means2d.data_ptr<float>(), conics.data_ptr<float>(),
                         depths.data_ptr<float>(), radii.data_ptr<int32_t>(), int(n_threads));
  return {means2d, conics, depths, radii};
}

std::vector<torch::Tensor> project_bwd(torch::Tensor means, torch::Tensor quats,
                                       torch::Tensor scales, torch::Tensor viewmats,
                                       torch::Tensor Ks, int64_t W, int64_t H, double near,
                                       double far, double eps2d, torch::Tensor v_means2d,
                                       torch::Tensor v_conics, torch::Tensor v_depths) {
  check(v_means2d, "grad means2d", torch::kFloat32);
  check(v_conics, "grad conics", torch::kFloat32);
  check(v_depths, "grad depths", torch::kFloat32);
  const int64_t C = viewmats.size(0), N = means.size(0);
  auto v_means = torch::zeros_like(means);
  auto v_quats = torch::zeros_like(quats);
  auto v_scales = torch::zeros_like(scales);
  auto v_viewmats = torch::zeros_like(viewmats);
  gscd_proj::project_bwd(means.data_ptr<float>(), quats.data_ptr<float>(),
                         scales.data_ptr<float>(), viewmats.data_ptr<float>(),
                         Ks.data_ptr<float>(), C, N, int(W), int(H), near, far, eps2d,
                         v_means2d.data_ptr<float>(), v_conics.data_ptr<float>(),
                         v_depths.data_ptr<float>(), v_means.data_ptr<float>(),
                         v_quats.data_ptr<float>(), v_scales.data_ptr<float>(),
                         v_viewmats.data_ptr<float>());
  return {v_means, v_quats, v_scales, v_viewmats};
}

std::vector<torch::Tensor> bin_tiles(torch::Tensor means2d, torch::Tensor radii,
                                     torch::Tensor depths, int64_t W, int64_t H, int64_t ts) {
  check(means2d, "means2d", torch::kFloat32);
  check(radii, "radii", torch::kInt32);
  check(depths, "depths", torch::kFloat32);
  const int64_t C = depths.size(0), N = depths.size(1);
  std::vector<int64_t> offsets, ids;
  gscd_proj::bin_tiles(means2d.data_ptr<float>(), radii.data_ptr<int32_t>(),
                       depths.data_ptr<float>(), C, N, int(W), int(H), int(ts), offsets, ids);
  auto o = torch::empty({int64_t(offsets.size())}, torch::kInt64);
  auto i = torch::empty({int64_t(ids.size())}, torch::kInt64);
  std::copy(offsets.begin(), offsets.end(), o.data_ptr<int64_t>());
  std::copy(ids.begin(), ids.end(), i.data_ptr<int64_t>());
  return {o, i};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("rasterize_fwd", &rasterize_fwd, "tile rasterizer forward");
  m.def("rasterize_bwd", &rasterize_bwd, "tile rasterizer backward");
  m.def("project_fwd", &project_fwd, "fused projection forward");
  m.def("project_bwd", &project_bwd, "fused projection backward");
  m.def("bin_tiles", &bin_tiles, "depth-sorted tile lists (CSR)");
}
