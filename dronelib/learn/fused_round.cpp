// One gradient round of a stack of small MLP Q-networks (dronelib/learn/stacked.py), without
// Python or autograd in between: forward, weighted Huber loss per run, and the gradients, by
// the same ATen ops, in the same order and layouts, as autograd's backward of
// stacked_forward + gather + huber_loss + mean (tests/test_fused_round.py checks the bits).
#include <torch/extension.h>

#include <algorithm>
#include <vector>

using at::Tensor;

// params: W0, b0, W1, b1, ... with transposed[i] true for a weight kept as W^T (R, in, out).
// spans: (start, stop, size) triples: rows [start, stop) take the mean over their first
// size columns. Returns the gradients in params' order and layouts, then loss (G,), q (G, B).
std::vector<Tensor> loss_and_grads(const std::vector<Tensor>& params,
                                   const std::vector<bool>& transposed, const Tensor& obs,
                                   const Tensor& action, const Tensor& y, const Tensor& weights,
                                   double delta, const std::vector<int64_t>& spans) {
  TORCH_CHECK(params.size() % 2 == 0 && params.size() == transposed.size(),
              "params must be weight, bias pairs with one transposed flag each");
  TORCH_CHECK(!spans.empty() && spans.size() % 3 == 0, "spans must be (start, stop, size) triples");
  const auto n_layers = static_cast<int64_t>(params.size() / 2);
  std::vector<Tensor> inputs, weights_as_batch2, hidden;
  Tensor x = obs;
  for (int64_t i = 0; i < n_layers; ++i) {
    const Tensor& w = params[2 * i];
    Tensor batch2 = transposed[2 * i] ? w : w.mT();
    inputs.push_back(x);
    weights_as_batch2.push_back(batch2);
    x = at::baddbmm(params[2 * i + 1].unsqueeze(1), x, batch2);
    if (i < n_layers - 1) {
      x = at::relu(x);
      hidden.push_back(x);
    }
  }
  const Tensor index = action.unsqueeze(2);
  const Tensor q = x.gather(2, index).select(2, 0);
  const Tensor weighted = weights * at::huber_loss(q, y, at::Reduction::None, delta);
  // d(sum of the runs' losses) / d weighted: 1 / size on a run's own columns (MeanBackward's
  // grad / numel, SliceBackward's zeros elsewhere).
  Tensor loss, d_weighted;
  const int64_t G = q.size(0), B = q.size(1);
  if (spans.size() == 3 && spans[2] == B) {
    loss = weighted.mean(1);
    d_weighted = at::ones({G, 1}, q.options()).expand({G, B}).div(B);
  } else {
    std::vector<Tensor> parts;
    d_weighted = at::zeros({G, B}, q.options());
    for (size_t s = 0; s < spans.size(); s += 3) {
      const int64_t start = spans[s], stop = spans[s + 1], size = spans[s + 2];
      parts.push_back(weighted.slice(0, start, stop).slice(1, 0, size).mean(1));
      d_weighted.slice(0, start, stop)
          .slice(1, 0, size)
          .copy_(at::ones({stop - start, 1}, q.options()).expand({stop - start, size}).div(size));
    }
    loss = parts.size() == 1 ? parts[0] : at::cat(parts);
  }
  const Tensor d_q = at::huber_loss_backward(d_weighted * weights, q, y, at::Reduction::None, delta);
  Tensor g = at::zeros_like(x).scatter_add_(2, index, d_q.unsqueeze(2));  // GatherBackward
  std::vector<Tensor> grads(params.size() + 2);
  for (int64_t i = n_layers - 1; i >= 0; --i) {
    // BaddbmmBackward: self's gradient summed over the broadcast batch, batch2's
    // batch1^T @ grad, batch1's grad @ batch2^T.
    grads[2 * i + 1] = g.sum(1);
    const Tensor d_batch2 = inputs[i].mT().bmm(g);
    grads[2 * i] = transposed[2 * i] ? d_batch2 : d_batch2.mT();
    if (i > 0) {
      g = at::threshold_backward(g.bmm(weights_as_batch2[i].mT()), hidden[i - 1], 0);
    }
  }
  // clip_grad_norm_'s norm of all the runs' gradients together: a bound on each run's own.
  const Tensor bound = at::linalg_vector_norm(
      at::stack(at::_foreach_norm(at::TensorList(grads.data(), params.size()))), 2);
  grads[params.size()] = loss;
  grads[params.size() + 1] = q;
  grads.push_back(bound);
  return grads;
}

// LockstepIntegers.draw (dronelib/learn/replay.py) except for its rare cases: row g's first
// sizes[g] draws from [0, bounds[g]) by Lemire's method on generator rows[g]'s words
// words[rows[g], start[rows[g]]:end[rows[g]]] (32-bit values kept in int64), 0 past them.
// Returns (draws (G, width), skipped (G,) bool) and advances start past the words read, but
// for the rows that met a word Lemire's method skips (skipped: start untouched, the caller
// redoes them word by word). Returns an empty draws tensor, touching nothing, if a row has
// fewer words ahead than width (the caller refills them and calls again).
std::vector<Tensor> lemire_draw(const Tensor& words, Tensor& start, const Tensor& end,
                                const std::vector<int64_t>& rows,
                                const std::vector<int64_t>& sizes,
                                const std::vector<int64_t>& bounds) {
  TORCH_CHECK(words.dim() == 2 && words.is_contiguous() && words.scalar_type() == at::kLong,
              "words must be a contiguous (generators, words) int64 tensor");
  for (const Tensor* t : {static_cast<const Tensor*>(&start), &end}) {
    TORCH_CHECK(t->dim() == 1 && t->is_contiguous() && t->scalar_type() == at::kLong &&
                    t->size(0) == words.size(0),
                "start and end must be contiguous int64 tensors, one entry per generator");
  }
  const auto G = static_cast<int64_t>(rows.size());
  TORCH_CHECK_VALUE(G >= 1 && sizes.size() == rows.size() && bounds.size() == rows.size(),
                    "rows, sizes and bounds must be as long as each other, and not empty");
  int64_t width = 0;
  for (int64_t g = 0; g < G; ++g) {
    TORCH_CHECK_VALUE(bounds[g] >= 1 && bounds[g] < (int64_t{1} << 32) && sizes[g] >= 1,
                      "bounds must be in [1, 2**32) and sizes >= 1, got bound ", bounds[g],
                      " and size ", sizes[g]);
    TORCH_CHECK_VALUE(rows[g] >= 0 && rows[g] < words.size(0), "row ", rows[g],
                      " is not a generator's");
    width = std::max(width, sizes[g]);
  }
  const int64_t stride = words.size(1);
  int64_t* st = start.mutable_data_ptr<int64_t>();
  const int64_t* en = end.const_data_ptr<int64_t>();
  for (int64_t g = 0; g < G; ++g) {
    if (st[rows[g]] + width > en[rows[g]]) return {at::empty({0}, words.options())};
  }
  Tensor out = at::zeros({G, width}, words.options());
  Tensor skipped = at::zeros({G}, words.options().dtype(at::kBool));
  const auto* w = reinterpret_cast<const uint64_t*>(words.const_data_ptr<int64_t>());
  int64_t* o = out.mutable_data_ptr<int64_t>();
  bool* skip = skipped.mutable_data_ptr<bool>();
  for (int64_t g = 0; g < G; ++g) {
    const auto n = static_cast<uint64_t>(bounds[g]);
    if (n == 1) continue;  // zeros, and no word read
    const uint64_t threshold = ((uint64_t{1} << 32) - n) % n;
    const uint64_t* row = w + rows[g] * stride + st[rows[g]];
    for (int64_t j = 0; j < sizes[g]; ++j) {
      const uint64_t m = row[j] * n;
      skip[g] = skip[g] || (m & 0xFFFFFFFFu) < threshold;
      o[g * width + j] = static_cast<int64_t>(m >> 32);
    }
  }
  for (int64_t g = 0; g < G; ++g) {
    if (!skip[g] && bounds[g] > 1) st[rows[g]] += sizes[g];
  }
  return {out, skipped};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("loss_and_grads", &loss_and_grads, "forward, loss and gradients of one stacked round");
  m.def("lemire_draw", &lemire_draw, "LockstepIntegers.draw's arithmetic on its words");
}
