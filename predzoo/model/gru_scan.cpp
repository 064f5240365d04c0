// The packed GRU scan of predzoo/model/gru.py, compiled: one fused loop per time step for the gate
// arithmetic (forward and backward), split over rows by at::parallel_for; the matrix products stay
// ATen's. Built on first use by predzoo/model/gru_kernel.py (torch.utils.cpp_extension).
//
// Layout and arithmetic are the eager scan's (see gru.py): x is packed time-major, step t holds the
// first bs[t] sequences; PyTorch's gate order r, z, n; tanh taken as 2 sigmoid(2x) - 1; the backward
// walks the steps back, accumulating the weight gradients step by step. Only float32, contiguous.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <math.h>

#include <cmath>
#include <cstdint>
#include <vector>

// glibc's vector expf (libmvec), declared so that GCC vectorises the loops below without -ffast-math:
// -ffast-math would let it reorder the arithmetic differently in the training and inference loops
// (their outputs must be the same bits), and GCC < 13 links crtfastmath.o (flush-to-zero for the
// whole process) into a shared library built with it.
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__GLIBC__)
extern "C" __attribute__((__simd__("notinbranch"))) float expf(float) noexcept;
#endif

namespace {

constexpr int64_t kGrain = 512;  // rows per parallel chunk: 2,852 lane nodes split across two threads

// The argument is kept to [-80, 80], where expf neither overflows nor underflows: libmvec sends any lane
// that would to a slow scalar path, which cost more than the whole loop on real lane-node inputs. The
// result moves by less than 2e-35.
inline float sigmoid(float v) {
  v = v < -80.0f ? -80.0f : v;  // comparisons, not std::fmin/fmax, so that GCC vectorises them
  v = v > 80.0f ? 80.0f : v;
  return 1.0f / (1.0f + expf(-v));
}

// One unit of one step: gates r, z, the candidate n, and h - n. Shared by the training and inference
// loops so that both compute the same bits.
struct Gates {
  float r, z, n, diff;
};
// x_* = W_i* x + b_i* and h_* = W_h* h + b_h* of the unit; prev its state before the step.
inline Gates gates(float x_r, float x_z, float x_n, float h_r, float h_z, float h_n, float prev) {
  const float r = sigmoid(x_r + h_r), z = sigmoid(x_z + h_z);
  const float n = 2.0f * sigmoid(2.0f * (x_n + r * h_n)) - 1.0f;
  return {r, z, n, prev - n};  // h' = n + z (h - n)
}

// One step's gates for rows [0, m): the new state h, and what the backward needs (gates r and z, the
// derivatives of the nonlinearities scaled by what they multiply).
void forward_rows(int64_t m, int64_t H, const float *__restrict gi, const float *__restrict gh,
                  const float *__restrict prev, float *__restrict h, float *__restrict rz,
                  float *__restrict d_gate, float *__restrict d_tanh) {
  for (int64_t i = 0; i < m; i++) {
    const float *a = gi + i * 3 * H, *b = gh + i * 3 * H, *p = prev + i * H;
    float *out = h + i * H, *g = rz + i * 2 * H, *dg = d_gate + i * 2 * H, *dt = d_tanh + i * H;
    for (int64_t j = 0; j < H; j++) {
      const float h_n = b[2 * H + j];
      const Gates s = gates(a[j], a[H + j], a[2 * H + j], b[j], b[H + j], h_n, p[j]);
      out[j] = s.n + s.z * s.diff;
      g[j] = s.r;
      g[H + j] = s.z;
      dt[j] = 1.0f - s.n * s.n;
      dg[j] = s.r * (1.0f - s.r) * h_n;  // r scales W_hn h + b_hn
      dg[H + j] = s.z * (1.0f - s.z) * s.diff;
    }
  }
}

// The same without keeping anything (inference): h is updated in place.
void infer_rows(int64_t m, int64_t H, const float *__restrict gi, const float *__restrict gh,
                float *__restrict h) {
  for (int64_t i = 0; i < m; i++) {
    const float *a = gi + i * 3 * H, *b = gh + i * 3 * H;
    float *p = h + i * H;
    for (int64_t j = 0; j < H; j++) {
      const Gates s = gates(a[j], a[H + j], a[2 * H + j], b[j], b[H + j], b[2 * H + j], p[j]);
      p[j] = s.n + s.z * s.diff;
    }
  }
}

// One step back for rows [0, m): gradients of the input and hidden pre-activations; dh is replaced by
// z * dh, the part of it that flows straight to the previous state (the caller adds the rest).
void backward_rows(int64_t m, int64_t H, float *__restrict dh, const float *__restrict rz,
                   const float *__restrict d_gate, const float *__restrict d_tanh, float *__restrict d_gi,
                   float *__restrict d_gh) {
  for (int64_t i = 0; i < m; i++) {
    const float *s = rz + i * 2 * H, *dg = d_gate + i * 2 * H, *dt = d_tanh + i * H;
    float *g = dh + i * H, *di = d_gi + i * 3 * H, *dq = d_gh + i * 3 * H;
    for (int64_t j = 0; j < H; j++) {
      const float gj = g[j], through = gj * s[H + j];
      const float dn = (gj - through) * dt[j];  // h' = (1 - z) n + z h
      const float dr = dn * dg[j], dz = gj * dg[H + j];
      g[j] = through;
      di[j] = dr;
      di[H + j] = dz;
      di[2 * H + j] = dn;
      dq[j] = dr;
      dq[H + j] = dz;
      dq[2 * H + j] = dn * s[j];
    }
  }
}

// What the loops' raw pointers rely on: the packed layout (a first step, steps that never grow, rows
// that add up to x's), a GRU's weight shapes, float32 tensors in CPU memory.
void check_layout(const at::Tensor &x, const std::vector<int64_t> &bs, const at::Tensor &w_ih,
                  const at::Tensor &w_hh) {
  TORCH_CHECK(!bs.empty() && bs[0] > 0, "GRU scan: batch_sizes must start with a positive step");
  int64_t total = 0;
  for (size_t t = 0; t < bs.size(); t++) {
    TORCH_CHECK(bs[t] > 0 && (t == 0 || bs[t] <= bs[t - 1]), "GRU scan: batch_sizes must be positive and non-increasing");
    total += bs[t];
  }
  TORCH_CHECK(x.dim() == 2 && x.size(0) == total, "GRU scan: x must hold sum(batch_sizes) rows");
  TORCH_CHECK(x.device().is_cpu() && w_ih.device().is_cpu() && w_hh.device().is_cpu(), "GRU scan: CPU tensors only");
  TORCH_CHECK(x.scalar_type() == at::kFloat && w_ih.scalar_type() == at::kFloat && w_hh.scalar_type() == at::kFloat,
              "GRU scan: float32 only");
  const int64_t H = w_hh.size(1);
  TORCH_CHECK(w_hh.dim() == 2 && w_hh.size(0) == 3 * H && w_ih.dim() == 2 && w_ih.size(0) == 3 * H &&
                  w_ih.size(1) == x.size(1),
              "GRU scan: weights must be (3H, input) and (3H, H)");
}

// The biases of the forward, and the backward's saved tensors, whose rows it walks by pointer.
void check_rows(const at::Tensor &t, int64_t rows, int64_t width, const char *what) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == at::kFloat && t.is_contiguous() && t.numel() == rows * width,
              "GRU scan: ", what, " must be a contiguous float32 CPU tensor of ", rows, " x ", width);
}

}  // namespace

// Returns the state after every packed row's step, and (train) the gates and derivatives the backward
// needs; empty tensors for those otherwise.
std::vector<at::Tensor> scan_forward(const at::Tensor &x_, const std::vector<int64_t> &bs, const at::Tensor &w_ih,
                                     const at::Tensor &b_ih, const at::Tensor &w_hh, const at::Tensor &b_hh,
                                     bool train) {
  check_layout(x_, bs, w_ih, w_hh);
  const at::Tensor x = x_.contiguous();
  const int64_t H = w_hh.size(1), n = bs[0];
  check_rows(b_ih, 1, 3 * H, "b_ih");
  check_rows(b_hh, 1, 3 * H, "b_hh");
  const auto opt = x.options();
  at::Tensor states = at::empty({x.size(0), H}, opt), rz, d_gate, d_tanh;
  if (train) {
    rz = at::empty({x.size(0), 2 * H}, opt);
    d_gate = at::empty({x.size(0), 2 * H}, opt);
    d_tanh = at::empty({x.size(0), H}, opt);
  }
  at::Tensor gi = at::empty({n, 3 * H}, opt), gh = at::empty({n, 3 * H}, opt), zero = at::zeros({n, H}, opt);
  const at::Tensor w_ih_t = w_ih.t(), w_hh_t = w_hh.t();
  at::Tensor h = train ? at::Tensor() : zero;  // inference: one state, updated in place
  int64_t start = 0, previous = -1;
  for (const int64_t m : bs) {
    const at::Tensor prev = train ? (previous < 0 ? zero : states.narrow(0, previous, m)) : h;
    at::Tensor gi_m = gi.narrow(0, 0, m), gh_m = gh.narrow(0, 0, m);
    at::addmm_out(gi_m, b_ih, x.narrow(0, start, m), w_ih_t);
    at::addmm_out(gh_m, b_hh, prev.narrow(0, 0, m), w_hh_t);
    const float *a = gi.data_ptr<float>(), *b = gh.data_ptr<float>(), *p = prev.data_ptr<float>();
    if (train) {
      float *out = states.data_ptr<float>() + start * H, *g = rz.data_ptr<float>() + start * 2 * H;
      float *dg = d_gate.data_ptr<float>() + start * 2 * H, *dt = d_tanh.data_ptr<float>() + start * H;
      at::parallel_for(0, m, kGrain, [&](int64_t lo, int64_t hi) {
        forward_rows(hi - lo, H, a + lo * 3 * H, b + lo * 3 * H, p + lo * H, out + lo * H, g + lo * 2 * H,
                     dg + lo * 2 * H, dt + lo * H);
      });
    } else {
      float *state = h.data_ptr<float>();
      at::parallel_for(0, m, kGrain, [&](int64_t lo, int64_t hi) {
        infer_rows(hi - lo, H, a + lo * 3 * H, b + lo * 3 * H, state + lo * H);
      });
    }
    previous = start;
    start += m;
  }
  if (!train) return {h, at::Tensor(), at::Tensor(), at::Tensor()};
  return {states, rz, d_gate, d_tanh};
}

// Gradients of x (undefined unless need_x) and of w_ih, b_ih, w_hh, b_hh, given grad_h (bs[0], H),
// the gradient of each sequence's last state.
std::vector<at::Tensor> scan_backward(const at::Tensor &grad_h_, const at::Tensor &x, const std::vector<int64_t> &bs,
                                      const at::Tensor &w_ih, const at::Tensor &w_hh, const at::Tensor &states,
                                      const at::Tensor &rz, const at::Tensor &d_gate, const at::Tensor &d_tanh,
                                      bool need_x) {
  check_layout(x, bs, w_ih, w_hh);
  const at::Tensor grad_h = grad_h_.contiguous();
  const int64_t H = w_hh.size(1), n = bs[0], T = static_cast<int64_t>(bs.size()), rows = x.size(0);
  check_rows(states, rows, H, "states");
  check_rows(rz, rows, 2 * H, "rz");
  check_rows(d_gate, rows, 2 * H, "d_gate");
  check_rows(d_tanh, rows, H, "d_tanh");
  TORCH_CHECK(grad_h.dim() == 2 && grad_h.size(0) == n && grad_h.size(1) == H, "GRU scan: grad_h must be (batch_sizes[0], H)");
  std::vector<int64_t> starts(T, 0);
  for (int64_t t = 1; t < T; t++) starts[t] = starts[t - 1] + bs[t - 1];
  const auto opt = x.options();
  at::Tensor d_x = need_x ? at::empty_like(x) : at::Tensor();
  at::Tensor d_w_ih = at::zeros_like(w_ih), d_w_hh = at::zeros_like(w_hh);
  at::Tensor d_b_ih = at::zeros({3 * H}, opt), d_b_hh = at::zeros({3 * H}, opt);
  at::Tensor d_gi = at::empty({n, 3 * H}, opt), d_gh = at::empty({n, 3 * H}, opt);
  at::Tensor dh = at::zeros({n, H}, opt);
  for (int64_t t = T - 1; t >= 0; t--) {
    const int64_t m = bs[t], running_next = t + 1 < T ? bs[t + 1] : 0, s = starts[t];
    if (m > running_next)  // rows whose sequence ends at step t start their gradient here
      dh.narrow(0, running_next, m - running_next).copy_(grad_h.narrow(0, running_next, m - running_next));
    float *g = dh.data_ptr<float>();
    const float *gates = rz.data_ptr<float>() + s * 2 * H;
    const float *dg = d_gate.data_ptr<float>() + s * 2 * H, *dt = d_tanh.data_ptr<float>() + s * H;
    float *di = d_gi.data_ptr<float>(), *dq = d_gh.data_ptr<float>();
    at::parallel_for(0, m, kGrain, [&](int64_t lo, int64_t hi) {
      backward_rows(hi - lo, H, g + lo * H, gates + lo * 2 * H, dg + lo * 2 * H, dt + lo * H, di + lo * 3 * H,
                    dq + lo * 3 * H);
    });
    const at::Tensor d_gi_m = d_gi.narrow(0, 0, m), d_gh_m = d_gh.narrow(0, 0, m);
    if (t) d_w_hh.addmm_(d_gh_m.t(), states.narrow(0, starts[t - 1], m));  // the first step starts at zero
    d_b_hh.add_(d_gh_m.sum(0));
    d_w_ih.addmm_(d_gi_m.t(), x.narrow(0, s, m));
    d_b_ih.add_(d_gi_m.sum(0));
    if (need_x) {
      at::Tensor d_x_m = d_x.narrow(0, s, m);
      at::mm_out(d_x_m, d_gi_m, w_ih);
    }
    dh.narrow(0, 0, m).addmm_(d_gh_m, w_hh);  // in place: z * dh is already there
  }
  return {d_x, d_w_ih, d_b_ih, d_w_hh, d_b_hh};
}

// Both release the interpreter lock while they run, as torch's own operators do.
PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("scan_forward", &scan_forward, "packed GRU scan, forward", py::call_guard<py::gil_scoped_release>());
  m.def("scan_backward", &scan_backward, "packed GRU scan, backward", py::call_guard<py::gil_scoped_release>());
}
