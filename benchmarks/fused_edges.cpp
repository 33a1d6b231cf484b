// A fused EGN edge block for CPUs: a measured prototype, not used by the package
// (benchmarks/fused_edges.py builds it, checks it against sb3_hepn.nn.egn.EGNLayer and times it).
//
// For every edge (b, i, j) of a batch of graphs it evaluates, in one pass and without
// materialising any edge tensor (docs/method.md, "EGN layer"):
//
//   d    = x_i - x_j                           (C = 2 channels in R^2)
//   e    = [|d_0|^2, <d_0, d_1>, |d_1|^2, w_ij]
//   m    = SiLU(W2 SiLU(a_i + b_j + We e) + b2)   with a = w_i(h) (its bias included), b = w_j(h)
//   t    = tanh(W4 SiLU(W3 m + b3))
//   xupd_i = sum_j w_ij t_c d_c / max(sum_j w_ij, eps),   magg_i = sum_j w_ij m / max(sum_j w_ij, eps)
//
// and the gradients of every input and weight; the backward pass recomputes each edge's forward
// values instead of storing them. Edges are processed in blocks of L, one SIMD lane per edge;
// weight gradients are accumulated per thread and per lane, then summed. Widths are fixed:
// message_dim = coord_hidden_dim = 16, two channels in the plane.
#include <torch/extension.h>
#include <omp.h>
#include <cmath>
#include <vector>

constexpr int F = 16, HX = 16, C = 2, N = 2, E = 4, CN = C * N, L = 16;
#define SIMD _Pragma("omp simd")

struct Block {  // one block of L edges: indices and forward intermediates, lane-minor
  int64_t bi[L], bj[L];
  float d[CN][L], w[L], e[E][L];
  float p[F][L], sp[F][L], s[F][L], z[F][L], sz[F][L], m[F][L], y[HX][L], sy[HX][L], r[HX][L], t[C][L];
};

struct Params { const float *We, *W2, *b2, *W3, *b3, *W4; };  // row-major (out, in)

// edges [e0, e1) of the flattened (b, i, j) grid with M nodes per graph
static void load_block(Block& q, int64_t e0, int64_t e1, int64_t M, const float* X, const float* w) {
  int64_t bi = e0 / M, j = e0 % M, b = bi / M;  // one division per block, then counters
  for (int l = 0; l < L; ++l) {
    const bool valid = e0 + l < e1;
    const int64_t i_ = valid ? bi : e0 / M, j_ = valid ? j : e0 % M, b_ = valid ? b : (e0 / M) / M;
    q.bi[l] = i_; q.bj[l] = b_ * M + j_;
    q.w[l] = valid ? w[e0 + l] : 0.f;  // padding lanes repeat the first edge with weight 0
    for (int k = 0; k < CN; ++k) q.d[k][l] = X[i_ * CN + k] - X[q.bj[l] * CN + k];
    if (++j == M) { j = 0; if (++bi % M == 0) ++b; }
  }
}

static void forward_block(Block& q, const Params& P, const float* a, const float* b) {
  SIMD for (int l = 0; l < L; ++l) {
    q.e[0][l] = q.d[0][l] * q.d[0][l] + q.d[1][l] * q.d[1][l];
    q.e[1][l] = q.d[0][l] * q.d[2][l] + q.d[1][l] * q.d[3][l];
    q.e[2][l] = q.d[2][l] * q.d[2][l] + q.d[3][l] * q.d[3][l];
    q.e[3][l] = q.w[l];
  }
  for (int f = 0; f < F; ++f) {
    for (int l = 0; l < L; ++l) q.p[f][l] = a[q.bi[l] * F + f] + b[q.bj[l] * F + f];
    for (int k = 0; k < E; ++k) { const float wk = P.We[f * E + k]; SIMD for (int l = 0; l < L; ++l) q.p[f][l] += wk * q.e[k][l]; }
    SIMD for (int l = 0; l < L; ++l) { q.sp[f][l] = 1.f / (1.f + std::exp(-q.p[f][l])); q.s[f][l] = q.p[f][l] * q.sp[f][l]; }
  }
  for (int f = 0; f < F; ++f) {
    float acc[L]; SIMD for (int l = 0; l < L; ++l) acc[l] = P.b2[f];
    for (int g = 0; g < F; ++g) { const float wg = P.W2[f * F + g]; SIMD for (int l = 0; l < L; ++l) acc[l] += wg * q.s[g][l]; }
    SIMD for (int l = 0; l < L; ++l) { q.z[f][l] = acc[l]; q.sz[f][l] = 1.f / (1.f + std::exp(-acc[l])); q.m[f][l] = acc[l] * q.sz[f][l]; }
  }
  for (int k = 0; k < HX; ++k) {
    float acc[L]; SIMD for (int l = 0; l < L; ++l) acc[l] = P.b3[k];
    for (int f = 0; f < F; ++f) { const float wf = P.W3[k * F + f]; SIMD for (int l = 0; l < L; ++l) acc[l] += wf * q.m[f][l]; }
    SIMD for (int l = 0; l < L; ++l) { q.y[k][l] = acc[l]; q.sy[k][l] = 1.f / (1.f + std::exp(-acc[l])); q.r[k][l] = acc[l] * q.sy[k][l]; }
  }
  for (int c = 0; c < C; ++c) {
    float acc[L] = {0};
    for (int k = 0; k < HX; ++k) { const float wk = P.W4[c * HX + k]; SIMD for (int l = 0; l < L; ++l) acc[l] += wk * q.r[k][l]; }
    SIMD for (int l = 0; l < L; ++l) q.t[c][l] = std::tanh(acc[l]);
  }
}

static Params params(const torch::Tensor& We, const torch::Tensor& W2, const torch::Tensor& b2,
                     const torch::Tensor& W3, const torch::Tensor& b3, const torch::Tensor& W4) {
  return {We.data_ptr<float>(), W2.data_ptr<float>(), b2.data_ptr<float>(), W3.data_ptr<float>(), b3.data_ptr<float>(), W4.data_ptr<float>()};
}

// rows [b0, b1) of thread t: edges [b0 M M, b1 M M)
#define THREAD_ROWS(B)                                             \
  const int T_ = omp_get_num_threads(), t_ = omp_get_thread_num(); \
  const int64_t b0 = (B) * t_ / T_, b1 = (B) * (t_ + 1) / T_;

std::vector<torch::Tensor> forward(torch::Tensor a, torch::Tensor b, torch::Tensor X, torch::Tensor w,
                                   torch::Tensor We, torch::Tensor W2, torch::Tensor b2, torch::Tensor W3,
                                   torch::Tensor b3, torch::Tensor W4, double eps) {
  const int64_t B = a.size(0), M = a.size(1);
  auto xupd = torch::zeros_like(X), magg = torch::zeros_like(a);
  const Params P = params(We, W2, b2, W3, b3, W4);
  const float *pa = a.data_ptr<float>(), *pb = b.data_ptr<float>(), *pX = X.data_ptr<float>(), *pw = w.data_ptr<float>();
  float *px = xupd.data_ptr<float>(), *pm = magg.data_ptr<float>();
#pragma omp parallel
  {
    THREAD_ROWS(B)
    Block q;
    const int64_t e1 = b1 * M * M;
    for (int64_t e0 = b0 * M * M; e0 < e1; e0 += L) {
      load_block(q, e0, std::min(e0 + L, e1), M, pX, pw);
      forward_block(q, P, pa, pb);
      for (int l = 0; l < L; ++l) {
        const float wl = q.w[l];
        if (wl == 0.f) continue;
        const int64_t bi = q.bi[l];
        for (int c = 0; c < C; ++c)
          for (int n = 0; n < N; ++n) px[bi * CN + c * N + n] += wl * q.t[c][l] * q.d[c * N + n][l];
        for (int f = 0; f < F; ++f) pm[bi * F + f] += wl * q.m[f][l];
      }
    }
    for (int64_t bi = b0 * M; bi < b1 * M; ++bi) {
      float sw = 0.f;
      for (int64_t j = 0; j < M; ++j) sw += pw[bi * M + j];
      const float D = std::max(sw, (float)eps);
      for (int k = 0; k < CN; ++k) px[bi * CN + k] /= D;
      for (int f = 0; f < F; ++f) pm[bi * F + f] /= D;
    }
  }
  return {xupd, magg};
}

std::vector<torch::Tensor> backward(torch::Tensor gx, torch::Tensor gm, torch::Tensor xupd, torch::Tensor magg,
                                    torch::Tensor a, torch::Tensor b, torch::Tensor X, torch::Tensor w,
                                    torch::Tensor We, torch::Tensor W2, torch::Tensor b2, torch::Tensor W3,
                                    torch::Tensor b3, torch::Tensor W4, double eps) {
  const int64_t B = a.size(0), M = a.size(1);
  auto ga = torch::zeros_like(a), gb = torch::zeros_like(b), gX = torch::zeros_like(X), gw = torch::zeros_like(w);
  const Params P = params(We, W2, b2, W3, b3, W4);
  const float *pa = a.data_ptr<float>(), *pb = b.data_ptr<float>(), *pX = X.data_ptr<float>(), *pw = w.data_ptr<float>();
  const float *pgx = gx.data_ptr<float>(), *pgm = gm.data_ptr<float>(), *pxu = xupd.data_ptr<float>(), *pmg = magg.data_ptr<float>();
  float *pga = ga.data_ptr<float>(), *pgb = gb.data_ptr<float>(), *pgX = gX.data_ptr<float>(), *pgw = gw.data_ptr<float>();
  constexpr int WS = F * E + F * F + F + HX * F + HX + C * HX;  // one copy of every weight
  const int T = omp_get_max_threads();
  std::vector<float> lanes(static_cast<size_t>(T) * WS * L, 0.f);  // per thread, per lane weight gradients
  // per-node scalars of the weighted means: 1 / D, whether D is clamped, <g, out>
  std::vector<float> invD(B * M), dot_out(B * M);
  std::vector<char> clamped(B * M);
#pragma omp parallel
  {
    THREAD_ROWS(B)
    for (int64_t bi = b0 * M; bi < b1 * M; ++bi) {
      float sw = 0.f, dot = 0.f;
      for (int64_t j = 0; j < M; ++j) sw += pw[bi * M + j];
      for (int k = 0; k < CN; ++k) dot += pgx[bi * CN + k] * pxu[bi * CN + k];
      for (int f = 0; f < F; ++f) dot += pgm[bi * F + f] * pmg[bi * F + f];
      invD[bi] = 1.f / std::max(sw, (float)eps); clamped[bi] = !(sw > (float)eps); dot_out[bi] = dot;
    }
    float* G = lanes.data() + static_cast<size_t>(t_) * WS * L;
    float (*gWe)[L] = reinterpret_cast<float (*)[L]>(G);
    float (*gW2)[L] = gWe + F * E; float (*gb2)[L] = gW2 + F * F; float (*gW3)[L] = gb2 + F;
    float (*gb3)[L] = gW3 + HX * F; float (*gW4)[L] = gb3 + HX;
    Block q;
    float coef[L], gxl[CN][L], gml[F][L], gc[C][L], gr[HX][L], gy[HX][L], gmv[F][L], gz[F][L], gs[F][L], gp[F][L], ge[E][L], gd[CN][L], gwl[L];
    const int64_t e1 = b1 * M * M;
    for (int64_t e0 = b0 * M * M; e0 < e1; e0 += L) {
      load_block(q, e0, std::min(e0 + L, e1), M, pX, pw);
      forward_block(q, P, pa, pb);
      for (int l = 0; l < L; ++l) {
        const int64_t bi = q.bi[l];
        coef[l] = q.w[l] * invD[bi];
        for (int k = 0; k < CN; ++k) gxl[k][l] = pgx[bi * CN + k];
        for (int f = 0; f < F; ++f) gml[f][l] = pgm[bi * F + f];
      }
      // weighted means: d out_i / d w_ij = (v_ij - out_i) / D (no out_i term when D is clamped)
      for (int l = 0; l < L; ++l) {
        const int64_t bi = q.bi[l];
        float dot = 0.f;
        for (int c = 0; c < C; ++c) for (int n = 0; n < N; ++n) dot += gxl[c * N + n][l] * q.t[c][l] * q.d[c * N + n][l];
        for (int f = 0; f < F; ++f) dot += gml[f][l] * q.m[f][l];
        gwl[l] = (dot - (clamped[bi] ? 0.f : dot_out[bi])) * invD[bi];
      }
      for (int c = 0; c < C; ++c) SIMD for (int l = 0; l < L; ++l) {
        float gt = 0.f;
        for (int n = 0; n < N; ++n) { gt += gxl[c * N + n][l] * q.d[c * N + n][l]; gd[c * N + n][l] = coef[l] * gxl[c * N + n][l] * q.t[c][l]; }
        gc[c][l] = coef[l] * gt * (1.f - q.t[c][l] * q.t[c][l]);
      }
      for (int k = 0; k < HX; ++k) {
        SIMD for (int l = 0; l < L; ++l) gr[k][l] = 0.f;
        for (int c = 0; c < C; ++c) { const float wc = P.W4[c * HX + k]; SIMD for (int l = 0; l < L; ++l) { gr[k][l] += wc * gc[c][l]; gW4[c * HX + k][l] += gc[c][l] * q.r[k][l]; } }
        SIMD for (int l = 0; l < L; ++l) { gy[k][l] = gr[k][l] * q.sy[k][l] * (1.f + q.y[k][l] * (1.f - q.sy[k][l])); gb3[k][l] += gy[k][l]; }
      }
      for (int f = 0; f < F; ++f) {
        SIMD for (int l = 0; l < L; ++l) gmv[f][l] = coef[l] * gml[f][l];
        for (int k = 0; k < HX; ++k) { const float wk = P.W3[k * F + f]; SIMD for (int l = 0; l < L; ++l) { gmv[f][l] += wk * gy[k][l]; gW3[k * F + f][l] += gy[k][l] * q.m[f][l]; } }
        SIMD for (int l = 0; l < L; ++l) { gz[f][l] = gmv[f][l] * q.sz[f][l] * (1.f + q.z[f][l] * (1.f - q.sz[f][l])); gb2[f][l] += gz[f][l]; }
      }
      for (int g = 0; g < F; ++g) {
        SIMD for (int l = 0; l < L; ++l) gs[g][l] = 0.f;
        for (int f = 0; f < F; ++f) { const float wf = P.W2[f * F + g]; SIMD for (int l = 0; l < L; ++l) { gs[g][l] += wf * gz[f][l]; gW2[f * F + g][l] += gz[f][l] * q.s[g][l]; } }
        SIMD for (int l = 0; l < L; ++l) gp[g][l] = gs[g][l] * q.sp[g][l] * (1.f + q.p[g][l] * (1.f - q.sp[g][l]));
      }
      for (int k = 0; k < E; ++k) SIMD for (int l = 0; l < L; ++l) ge[k][l] = 0.f;
      for (int g = 0; g < F; ++g)
        for (int k = 0; k < E; ++k) { const float wk = P.We[g * E + k]; SIMD for (int l = 0; l < L; ++l) { ge[k][l] += wk * gp[g][l]; gWe[g * E + k][l] += gp[g][l] * q.e[k][l]; } }
      // e = [|d0|^2, <d0,d1>, |d1|^2, w]
      SIMD for (int l = 0; l < L; ++l) {
        for (int n = 0; n < N; ++n) {
          gd[n][l] += 2.f * ge[0][l] * q.d[n][l] + ge[1][l] * q.d[N + n][l];
          gd[N + n][l] += ge[1][l] * q.d[n][l] + 2.f * ge[2][l] * q.d[N + n][l];
        }
        gwl[l] += ge[3][l];
      }
      const int valid = static_cast<int>(std::min<int64_t>(L, e1 - e0));
      for (int l = 0; l < valid; ++l) {
        const int64_t bi = q.bi[l], bj = q.bj[l];
        pgw[e0 + l] = gwl[l];
        for (int f = 0; f < F; ++f) { pga[bi * F + f] += gp[f][l]; pgb[bj * F + f] += gp[f][l]; }
        for (int k = 0; k < CN; ++k) { pgX[bi * CN + k] += gd[k][l]; pgX[bj * CN + k] -= gd[k][l]; }
      }
    }
  }
  std::vector<torch::Tensor> out = {ga, gb, gX, gw};
  const torch::Tensor* shapes[6] = {&We, &W2, &b2, &W3, &b3, &W4};
  int64_t off = 0;
  for (int k = 0; k < 6; ++k) {
    auto g = torch::zeros_like(*shapes[k]);
    float* pg = g.data_ptr<float>();
    const int64_t size = shapes[k]->numel();
    for (int t = 0; t < T; ++t)
      for (int64_t u = 0; u < size; ++u)
        for (int l = 0; l < L; ++l) pg[u] += lanes[(static_cast<size_t>(t) * WS + off + u) * L + l];
    off += size;
    out.push_back(g);
  }
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward);
  m.def("backward", &backward);
}
