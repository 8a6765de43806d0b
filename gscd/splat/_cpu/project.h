// Fused gsplat-"classic" projection (forward and hand-written backward) and tile binning.
//
// Mirrors gscd/splat/projection.py (project_gaussians, bin_gaussians) exactly, including the
// treatment of culled entries (z outside [near, far] -> z replaced by 1, degenerate 2D
// covariance -> det replaced by 1), so that gradients agree with autograd through the PyTorch
// version. Per Gaussian the maths is explicit 3x3/2x3 algebra in double (no batched matmuls);
// camera-pose gradients are summed per camera in double. The forward runs on threads of our
// own (the same bits at any count); the backward on torch's, whose per-thread camera sums depend
// on the count (one thread by default).
#pragma once
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <thread>
#include <vector>

namespace gscd_proj {

// Calls make_worker() once per thread (its scratch buffers) and the worker it returns on
// items 0 .. n-1, each exactly once, taken in turn from a shared counter, on n_threads threads
// of our own (not torch's pool). Items must write disjoint outputs; a worker must not throw.
template <class MakeWorker>
void for_each_item(int64_t n, int n_threads, const MakeWorker& make_worker) {
  std::atomic<int64_t> next{0};
  auto run = [&]() {
    auto work = make_worker();
    for (int64_t i = next.fetch_add(1); i < n; i = next.fetch_add(1)) work(i);
  };
  const int64_t extra = std::min<int64_t>(std::max(n_threads, 1), n) - 1;
  std::vector<std::thread> pool;
  for (int64_t t = 0; t < extra; ++t) pool.emplace_back(run);
  run();
  for (auto& th : pool) th.join();
}

constexpr float kAlphaThreshold = 1.0f / 255.0f;
constexpr float kMaxExtend = 3.33f;

struct Cam {
  double R[9], t[3], fx, fy, cx, cy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg;
};

inline std::vector<Cam> load_cams(const float* viewmats, const float* Ks, int64_t C, int W, int H) {
  std::vector<Cam> cams(C);
  for (int64_t c = 0; c < C; ++c) {
    const float* V = viewmats + c * 16;
    const float* K = Ks + c * 9;
    Cam& k = cams[c];
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) k.R[i * 3 + j] = V[i * 4 + j];
      k.t[i] = V[i * 4 + 3];
    }
    k.fx = K[0]; k.fy = K[4]; k.cx = K[2]; k.cy = K[5];
    const double tan_fovx = 0.5 * W / k.fx, tan_fovy = 0.5 * H / k.fy;
    k.lim_x_pos = (W - k.cx) / k.fx + 0.3 * tan_fovx;
    k.lim_x_neg = k.cx / k.fx + 0.3 * tan_fovx;
    k.lim_y_pos = (H - k.cy) / k.fy + 0.3 * tan_fovy;
    k.lim_y_neg = k.cy / k.fy + 0.3 * tan_fovy;
  }
  return cams;
}

// Normalised quaternion (w,x,y,z), rotation R (row-major), M = R diag(s), Sigma = M M^T.
struct Covar {
  double q[4], qnorm, R[9], M[9], S[9];
};

inline void covar(const float* quat, const float* scale, Covar& o) {
  double n = std::sqrt(double(quat[0]) * quat[0] + double(quat[1]) * quat[1] +
                       double(quat[2]) * quat[2] + double(quat[3]) * quat[3]);
  o.qnorm = n;
  for (int i = 0; i < 4; ++i) o.q[i] = quat[i] / n;
  const double w = o.q[0], x = o.q[1], y = o.q[2], z = o.q[3];
  double* R = o.R;
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z); R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z); R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y); R[7] = 2 * (y * z + w * x); R[8] = 1 - 2 * (x * x + y * y);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) o.M[i * 3 + j] = R[i * 3 + j] * scale[j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      o.S[i * 3 + j] = o.M[i * 3] * o.M[j * 3] + o.M[i * 3 + 1] * o.M[j * 3 + 1] +
                       o.M[i * 3 + 2] * o.M[j * 3 + 2];
}

// out = A B (3x3), out = A^T B, out = A B^T.
inline void mm(const double* A, const double* B, double* o) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      o[i * 3 + j] = A[i * 3] * B[j] + A[i * 3 + 1] * B[3 + j] + A[i * 3 + 2] * B[6 + j];
}
inline void mtm(const double* A, const double* B, double* o) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      o[i * 3 + j] = A[i] * B[j] + A[3 + i] * B[3 + j] + A[6 + i] * B[6 + j];
}
inline void mmt(const double* A, const double* B, double* o) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      o[i * 3 + j] = A[i * 3] * B[j * 3] + A[i * 3 + 1] * B[j * 3 + 1] + A[i * 3 + 2] * B[j * 3 + 2];
}

// Per (camera, Gaussian) forward intermediates needed again by the backward.
struct Proj2D {
  double mc[3], Sc[9], z_safe, rz, ux, uy, tx, ty, J00, J02, J11, J12, a, b, c, det;
  bool in_range, det_ok, ux_free, uy_free;
};

inline void project_one(const float* mean, const Covar& cv, const Cam& k, double near,
                        double far, double eps2d, Proj2D& p) {
  for (int i = 0; i < 3; ++i)
    p.mc[i] = k.R[i * 3] * mean[0] + k.R[i * 3 + 1] * mean[1] + k.R[i * 3 + 2] * mean[2] + k.t[i];
  double tmp[9];
  mm(k.R, cv.S, tmp);
  mmt(tmp, k.R, p.Sc);
  const double x = p.mc[0], y = p.mc[1], z = p.mc[2];
  p.in_range = z >= near && z <= far;
  p.z_safe = p.in_range ? z : 1.0;
  p.rz = 1.0 / p.z_safe;
  const double u = x * p.rz, v = y * p.rz;
  p.ux = std::min(k.lim_x_pos, std::max(-k.lim_x_neg, u));
  p.uy = std::min(k.lim_y_pos, std::max(-k.lim_y_neg, v));
  p.ux_free = u > -k.lim_x_neg && u < k.lim_x_pos;
  p.uy_free = v > -k.lim_y_neg && v < k.lim_y_pos;
  p.tx = p.z_safe * p.ux;
  p.ty = p.z_safe * p.uy;
  p.J00 = k.fx * p.rz;
  p.J02 = -k.fx * p.tx * p.rz * p.rz;
  p.J11 = k.fy * p.rz;
  p.J12 = -k.fy * p.ty * p.rz * p.rz;
  const double* S = p.Sc;
  // j0 = (J00, 0, J02), j1 = (0, J11, J12); a = j0 S j0, b = j0 S j1, c = j1 S j1.
  p.a = p.J00 * p.J00 * S[0] + 2 * p.J00 * p.J02 * S[2] + p.J02 * p.J02 * S[8] + eps2d;
  p.b = p.J00 * (p.J11 * S[1] + p.J12 * S[2]) + p.J02 * (p.J11 * S[7] + p.J12 * S[8]);
  p.c = p.J11 * p.J11 * S[4] + 2 * p.J11 * p.J12 * S[5] + p.J12 * p.J12 * S[8] + eps2d;
  p.det = p.a * p.c - p.b * p.b;
  p.det_ok = p.in_range && p.det > 0;
}

inline void project_fwd(const float* means, const float* quats, const float* scales,
                        const float* opac, const float* viewmats, const float* Ks, int64_t C,
                        int64_t N, int W, int H, double near, double far, double eps2d,
                        float* means2d, float* conics, float* depths, int32_t* radii, int n_threads) {
  const std::vector<Cam> cams = load_cams(viewmats, Ks, C, W, H);
  constexpr int64_t kChunk = 2048;  // Gaussians per item (each Gaussian's outputs are its own)
  for_each_item((N + kChunk - 1) / kChunk, n_threads, [&]() { return [&](int64_t item) {
    Covar cv;
    Proj2D p;
    for (int64_t n = item * kChunk; n < std::min(N, (item + 1) * kChunk); ++n) {
      covar(quats + n * 4, scales + n * 3, cv);
      for (int64_t c = 0; c < C; ++c) {
        const Cam& k = cams[c];
        project_one(means + n * 3, cv, k, near, far, eps2d, p);
        const int64_t cn = c * N + n;
        const double det = p.det_ok ? p.det : 1.0;
        conics[cn * 3] = float(p.c / det);
        conics[cn * 3 + 1] = float(-p.b / det);
        conics[cn * 3 + 2] = float(p.a / det);
        const float mx = float(k.fx * p.mc[0] * p.rz + k.cx);
        const float my = float(k.fy * p.mc[1] * p.rz + k.cy);
        means2d[cn * 2] = mx;
        means2d[cn * 2 + 1] = my;
        depths[cn] = float(p.mc[2]);
        // Screen box in float, as the PyTorch version computes it.
        const float o = opac[n];
        bool ok = p.det_ok && o >= kAlphaThreshold;
        const float extend = std::min(
            kMaxExtend, std::sqrt(2.0f * std::log(std::max(o, kAlphaThreshold) / kAlphaThreshold)));
        const float rx = std::ceil(extend * std::sqrt(std::max(float(p.a), 0.0f)));
        const float ry = std::ceil(extend * std::sqrt(std::max(float(p.c), 0.0f)));
        ok = ok && !(rx <= 0 && ry <= 0);
        ok = ok && (mx + rx > 0) && (mx - rx < W) && (my + ry > 0) && (my - ry < H);
        ok = ok && std::isfinite(rx) && std::isfinite(ry) && std::isfinite(mx) && std::isfinite(my);
        radii[cn * 2] = ok ? int32_t(rx) : 0;
        radii[cn * 2 + 1] = ok ? int32_t(ry) : 0;
      }
    }
  }; });
}

// Gradients w.r.t. means (N,3), quats (N,4), scales (N,3) and viewmats (C,4,4) from those of
// means2d (C,N,2), conics (C,N,3) and depths (C,N).
inline void project_bwd(const float* means, const float* quats, const float* scales,
                        const float* viewmats, const float* Ks, int64_t C, int64_t N, int W, int H,
                        double near, double far, double eps2d, const float* v_means2d,
                        const float* v_conics, const float* v_depths, float* v_means,
                        float* v_quats, float* v_scales, float* v_viewmats) {
  const std::vector<Cam> cams = load_cams(viewmats, Ks, C, W, H);
  std::vector<double> v_cam_total(C * 12, 0.0);
  std::mutex lock;
  at::parallel_for(0, N, 2048, [&](int64_t begin, int64_t end) {
    std::vector<double> v_cam(C * 12, 0.0);  // per camera: v_R (9), v_t (3)
    Covar cv;
    Proj2D p;
    for (int64_t n = begin; n < end; ++n) {
      bool any = false;
      for (int64_t c = 0; c < C && !any; ++c) {
        const int64_t cn = c * N + n;
        any = v_means2d[cn * 2] != 0 || v_means2d[cn * 2 + 1] != 0 || v_conics[cn * 3] != 0 ||
              v_conics[cn * 3 + 1] != 0 || v_conics[cn * 3 + 2] != 0 || v_depths[cn] != 0;
      }
      if (!any) continue;  // outputs are already zero
      covar(quats + n * 4, scales + n * 3, cv);
      const float* m = means + n * 3;
      double vS[9] = {}, vm[3] = {};
      for (int64_t c = 0; c < C; ++c) {
        const Cam& k = cams[c];
        const int64_t cn = c * N + n;
        project_one(m, cv, k, near, far, eps2d, p);
        const double vA = v_conics[cn * 3], vB = v_conics[cn * 3 + 1], vC = v_conics[cn * 3 + 2];
        double va, vb, vc;
        if (p.det_ok) {
          const double id = 1.0 / p.det, id2 = id * id, a = p.a, b = p.b, cc = p.c;
          va = -vA * cc * cc * id2 + vB * b * cc * id2 + vC * (id - a * cc * id2);
          vb = 2 * vA * b * cc * id2 + vB * (-id - 2 * b * b * id2) + 2 * vC * a * b * id2;
          vc = vA * (id - a * cc * id2) + vB * a * b * id2 - vC * a * a * id2;
        } else {
          va = vC; vb = -vB; vc = vA;
        }
        // Symmetric upstream G = [[va, vb/2], [vb/2, vc]].
        const double g01 = 0.5 * vb;
        // J rows j0 = (J00, 0, J02), j1 = (0, J11, J12); v_Sc = J^T G J.
        const double J[6] = {p.J00, 0.0, p.J02, 0.0, p.J11, p.J12};
        double GJ[6];  // G J (2x3)
        for (int j = 0; j < 3; ++j) {
          GJ[j] = va * J[j] + g01 * J[3 + j];
          GJ[3 + j] = g01 * J[j] + vc * J[3 + j];
        }
        double vSc[9];
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j) vSc[i * 3 + j] = J[i] * GJ[j] + J[3 + i] * GJ[3 + j];
        // v_J = 2 G J Sc.
        double vJ[6];
        for (int r = 0; r < 2; ++r)
          for (int j = 0; j < 3; ++j)
            vJ[r * 3 + j] = 2 * (GJ[r * 3] * p.Sc[j] + GJ[r * 3 + 1] * p.Sc[3 + j] +
                                 GJ[r * 3 + 2] * p.Sc[6 + j]);
        const double rz = p.rz, x = p.mc[0], y = p.mc[1];
        const double vmx = v_means2d[cn * 2], vmy = v_means2d[cn * 2 + 1];
        double v_rz = k.fx * vJ[0] + k.fy * vJ[4] - 2 * k.fx * p.tx * rz * vJ[2] -
                      2 * k.fy * p.ty * rz * vJ[5] + k.fx * x * vmx + k.fy * y * vmy;
        const double v_tx = -k.fx * rz * rz * vJ[2], v_ty = -k.fy * rz * rz * vJ[5];
        double vx = k.fx * rz * vmx, vy = k.fy * rz * vmy, vz = v_depths[cn];
        double v_zs = p.ux * v_tx + p.uy * v_ty;
        if (p.ux_free) { const double vu = p.z_safe * v_tx; vx += rz * vu; v_rz += x * vu; }
        if (p.uy_free) { const double vv = p.z_safe * v_ty; vy += rz * vv; v_rz += y * vv; }
        if (p.in_range) vz += v_zs - rz * rz * v_rz;
        const double vmc[3] = {vx, vy, vz};
        double* vc_R = v_cam.data() + c * 12;
        for (int i = 0; i < 3; ++i) {
          vm[0] += k.R[i * 3] * vmc[i];
          vm[1] += k.R[i * 3 + 1] * vmc[i];
          vm[2] += k.R[i * 3 + 2] * vmc[i];
          for (int j = 0; j < 3; ++j) vc_R[i * 3 + j] += vmc[i] * m[j];
          vc_R[9 + i] += vmc[i];
        }
        // Sc = R S R^T: v_S += R^T vSc R, v_R += 2 vSc R S.
        double t1[9], t2[9];
        mtm(k.R, vSc, t1);
        mm(t1, k.R, t2);
        for (int i = 0; i < 9; ++i) vS[i] += t2[i];
        mm(vSc, k.R, t1);
        mm(t1, cv.S, t2);
        for (int i = 0; i < 9; ++i) vc_R[i] += 2 * t2[i];
      }
      for (int i = 0; i < 3; ++i) v_means[n * 3 + i] = float(vm[i]);
      // S = M M^T: v_M = 2 vS M (vS symmetric); M = Rq diag(s).
      double vM[9];
      mm(vS, cv.M, vM);
      const float* s = scales + n * 3;
      double vRq[9];
      for (int j = 0; j < 3; ++j) {
        double acc = 0;
        for (int i = 0; i < 3; ++i) {
          vM[i * 3 + j] *= 2;
          acc += vM[i * 3 + j] * cv.R[i * 3 + j];
          vRq[i * 3 + j] = vM[i * 3 + j] * s[j];
        }
        v_scales[n * 3 + j] = float(acc);
      }
      const double w = cv.q[0], x = cv.q[1], y = cv.q[2], z = cv.q[3];
      const double* g = vRq;
      double vq[4];
      vq[0] = 2 * (x * (g[7] - g[5]) + y * (g[2] - g[6]) + z * (g[3] - g[1]));
      vq[1] = 2 * (-2 * x * (g[4] + g[8]) + y * (g[3] + g[1]) + z * (g[6] + g[2]) + w * (g[7] - g[5]));
      vq[2] = 2 * (x * (g[3] + g[1]) - 2 * y * (g[0] + g[8]) + z * (g[7] + g[5]) + w * (g[2] - g[6]));
      vq[3] = 2 * (x * (g[6] + g[2]) + y * (g[7] + g[5]) - 2 * z * (g[0] + g[4]) + w * (g[3] - g[1]));
      const double dot = vq[0] * w + vq[1] * x + vq[2] * y + vq[3] * z;
      for (int i = 0; i < 4; ++i) v_quats[n * 4 + i] = float((vq[i] - dot * cv.q[i]) / cv.qnorm);
    }
    std::lock_guard<std::mutex> guard(lock);
    for (int64_t i = 0; i < C * 12; ++i) v_cam_total[i] += v_cam[i];
  });
  for (int64_t c = 0; c < C; ++c) {
    float* V = v_viewmats + c * 16;
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) V[i * 4 + j] = float(v_cam_total[c * 12 + i * 3 + j]);
      V[i * 4 + 3] = float(v_cam_total[c * 12 + 9 + i]);
    }
  }
}

// Sortable unsigned key of a float (ascending order of the floats).
inline uint32_t float_key(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

// Tile lists in CSR form, depth-sorted (stable in Gaussian index on ties), as bin_gaussians:
// a counting sort by tile over Gaussians visited in depth order (LSD radix sort of depths).
inline void bin_tiles(const float* means2d, const int32_t* radii, const float* depths, int64_t C,
                      int64_t N, int W, int H, int ts, std::vector<int64_t>& offsets,
                      std::vector<int64_t>& ids) {
  const int tiles_x = (W + ts - 1) / ts, tiles_y = (H + ts - 1) / ts;
  const int64_t n_tiles = int64_t(tiles_x) * tiles_y;
  offsets.assign(C * n_tiles + 1, 0);
  struct Box { int x0, x1, y0, y1; };
  std::vector<std::vector<int32_t>> orders(C);
  std::vector<Box> boxes(C * N);
  std::vector<uint32_t> keys, keys2;
  std::vector<int32_t> tmp;
  for (int64_t c = 0; c < C; ++c) {
    std::vector<int32_t>& order = orders[c];
    order.clear();
    keys.clear();
    for (int64_t n = 0; n < N; ++n) {
      const int64_t cn = c * N + n;
      if (radii[cn * 2] <= 0 || radii[cn * 2 + 1] <= 0) continue;
      const float mx = means2d[cn * 2], my = means2d[cn * 2 + 1];
      const float rx = float(radii[cn * 2]), ry = float(radii[cn * 2 + 1]);
      Box b;
      b.x0 = int(std::min<float>(tiles_x, std::max(0.0f, std::floor((mx - rx) / ts))));
      b.x1 = int(std::min<float>(tiles_x, std::max(0.0f, std::ceil((mx + rx) / ts))));
      b.y0 = int(std::min<float>(tiles_y, std::max(0.0f, std::floor((my - ry) / ts))));
      b.y1 = int(std::min<float>(tiles_y, std::max(0.0f, std::ceil((my + ry) / ts))));
      if (b.x1 <= b.x0 || b.y1 <= b.y0) continue;
      boxes[cn] = b;
      order.push_back(int32_t(n));
      keys.push_back(float_key(depths[cn]));
    }
    // LSD radix sort (stable) of order by keys, 4 passes of 8 bits.
    const size_t M = order.size();
    keys2.resize(M);
    tmp.resize(M);
    for (int shift = 0; shift < 32; shift += 8) {
      size_t cnt[257] = {};
      for (size_t i = 0; i < M; ++i) ++cnt[((keys[i] >> shift) & 255) + 1];
      if (cnt[((keys.empty() ? 0 : keys[0]) >> shift & 255) + 1] == M) continue;  // one bucket
      for (int b = 0; b < 256; ++b) cnt[b + 1] += cnt[b];
      for (size_t i = 0; i < M; ++i) {
        const size_t dst = cnt[(keys[i] >> shift) & 255]++;
        keys2[dst] = keys[i];
        tmp[dst] = order[i];
      }
      keys.swap(keys2);
      order.swap(tmp);
    }
    int64_t* cnt = offsets.data() + c * n_tiles + 1;
    for (int32_t n : order) {
      const Box& b = boxes[c * N + n];
      for (int ty = b.y0; ty < b.y1; ++ty)
        for (int tx = b.x0; tx < b.x1; ++tx) ++cnt[ty * tiles_x + tx];
    }
  }
  for (int64_t i = 0; i < C * n_tiles; ++i) offsets[i + 1] += offsets[i];
  ids.resize(offsets[C * n_tiles]);
  std::vector<int64_t> cursor(offsets.begin(), offsets.end() - 1);
  for (int64_t c = 0; c < C; ++c) {
    int64_t* cur = cursor.data() + c * n_tiles;
    for (int32_t n : orders[c]) {
      const Box& b = boxes[c * N + n];
      for (int ty = b.y0; ty < b.y1; ++ty)
        for (int tx = b.x0; tx < b.x1; ++tx) ids[cur[ty * tiles_x + tx]++] = n;
    }
  }
}

}  // namespace gscd_proj
