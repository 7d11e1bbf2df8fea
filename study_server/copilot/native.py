"""The learner's update, and the acting forward pass, as one C++ call each: the same ATen calls,
in the same order, on the same data.

``dqn._UpdatePass`` runs ~60 small torch ops per update from Python; each costs its Python binding
(argument parsing, wrapping, the autograd dispatch layer) on top of the kernel. This module
compiles (``torch.utils.cpp_extension.load_inline``, the machine's g++ and ninja, once per
environment, torch and source: ``build_key``, cached in torch's extension build folder) a C++
object that holds the very tensors the Python pass binds and calls the very ATen functions the
Python pass calls, in the same order, with the same arguments: the same kernels, so the same bits
(the tests hold the two paths to each other and to autograd over 1000 updates). The replay's random
draw stays in Python (numpy's generator is the saved sampler state); the C++ call starts at the
buffer's ``index_select``.

``Forward`` is ``network.DuelingForward.run`` the same way (the copilot's Q-values at every
step of play and training). The update releases the GIL for its whole run; the forward keeps
it, because its ops are so small that handing the GIL back and forth around each one (as torch's
Python bindings do) costs more than the op whenever other threads want it: with 8 participants in
one serving process the game loop spent more time waiting to re-take the GIL inside the forward
than anywhere else (py-spy over ``bench --sections load``).

``load()`` returns the compiled module, or ``None`` after one warning line when it cannot be
built (no compiler, no ninja, a failed build) or is switched off with ``STUDY_SERVER_NATIVE=0``;
the learner then runs the Python pass, bit for bit the same update, and the forward its Python
closure.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import sys
import threading
import warnings

try:
    import fcntl
except ImportError:  # not a POSIX system: no guard against a stale torch build lock
    fcntl = None  # type: ignore[assignment]

# The tensors the C++ update reads and writes besides the forward's layers (``_UpdatePass``
# names them so); the C++ source below declares one reference per name, in this order.
TENSORS = (
    # replay: storage, drawn indices, the batch and its obs / next-obs views
    "data", "actions", "idx", "batch", "b_actions", "obs_pair_3d", "pair_view",
    # forward buffers (DuelingForward's) besides the layers' own
    "h1", "h2", "ha", "hv", "adv", "val", "q", "mean", "n_actions",
    # TD target and loss
    "q_next", "q_target", "q_s", "next_actions", "next_q", "rewards", "discounts",
    "td_target", "q_sa", "one",
    # backward: the B rows of s of each activation, the weights, gradients
    "d_q", "d_q_wide", "neg_n_actions", "d_adv", "d_adv_t", "d_q_t", "d_ha", "d_hv",
    "d_ha_t", "d_hv_t", "h2_s", "h1_s", "ha_s", "hv_s", "obs_s",
    "w2", "wa1", "wa2", "wv1", "wv2",
    "gw1", "gb1", "gw2", "gb2", "gwa1", "gba1", "gwa2", "gba2", "gwv1", "gbv1", "gwv2", "gbv2",
    "d_h2", "d_h2_v", "d_z2", "d_z2_t", "d_h1", "d_z1", "d_z1_t",
    # clip and Adam
    "flat", "grad",
)  # fmt: skip

_SOURCE = r"""
#include <ATen/ATen.h>
#include <torch/csrc/utils/pybind.h>
#include <vector>

namespace {
using at::Tensor;

struct Update {
  std::vector<Tensor> t, fwd, copies;
  Update(std::vector<Tensor> named, std::vector<Tensor> layers, std::vector<Tensor> pairs)
      : t(std::move(named)), fwd(std::move(layers)), copies(std::move(pairs)) {
    TORCH_CHECK(t.size() == N_TENSORS && fwd.size() == 6 * 2 * 4 && copies.size() % 2 == 0,
                "wrong tensor count");
  }

  // One update: dqn._UpdatePass.gradient, then DQNLearner._clip_and_step, call for call.
  double run(Tensor exp_avg, Tensor exp_avg_sq, Tensor step, double lr, double beta1,
             double beta2, double eps, double max_norm) {
    pybind11::gil_scoped_release no_gil;
    UNPACK
    // ReplayBuffer.sample after its draw of idx.
    at::index_select_out(batch, data, 0, idx);
    at::index_select_out(b_actions, actions, 0, idx);
    obs_pair_3d.copy_(pair_view);
    // DuelingForward.run: per layer, addmm(bias, x, W^T) for the online then the target
    // network, then the activation over both after the trunk layers and the head's hidden ones.
    for (int layer = 0; layer < 6; ++layer) {
      for (int net = 0; net < 2; ++net) {
        Tensor* p = &fwd[(layer * 2 + net) * 4];  // bias, W^T, input rows, output rows
        at::addmm_out(p[3], p[0], p[2], p[1]);
      }
      if (layer == 0) at::tanh_out(h1, h1);
      if (layer == 1) at::tanh_out(h2, h2);
      if (layer == 3) {
        at::relu_(ha);
        at::relu_(hv);
      }
    }
    at::sum_out(mean, adv, {-1}, true);
    at::div_out(mean, mean, n_actions);
    at::add_out(q, val, adv);
    at::sub_out(q, q, mean);
    // TD target (double DQN) and the Huber loss.
    at::argmax_out(next_actions, q_next, 1, true);
    at::gather_out(next_q, q_target, 1, next_actions);
    at::addcmul_out(td_target, rewards, discounts, next_q);
    at::gather_out(q_sa, q_s, 1, b_actions);
    Tensor loss = at::smooth_l1_loss(q_sa, td_target, at::Reduction::Mean, 1.0);
    at::smooth_l1_loss_backward_out(d_q, one, q_sa, td_target, at::Reduction::Mean, 1.0);
    at::div_out(d_adv, d_q_wide, neg_n_actions).scatter_add_(1, b_actions, d_q);
    // Output layers.
    at::mm_out(gwa2, d_adv_t, ha_s);
    at::sum_out(gba2, d_adv, {0});
    at::mm_out(gwv2, d_q_t, hv_s);
    at::sum_out(gbv2, d_q, {0});
    at::mm_out(d_ha, d_adv, wa2);
    at::mm_out(d_hv, d_q, wv2);
    at::threshold_backward_out(d_ha, d_ha, ha_s, 0);
    at::threshold_backward_out(d_hv, d_hv, hv_s, 0);
    // Head hidden layers.
    at::mm_out(gwa1, d_ha_t, h2_s);
    at::sum_out(gba1, d_ha, {0});
    at::mm_out(gwv1, d_hv_t, h2_s);
    at::sum_out(gbv1, d_hv, {0});
    at::add_out(d_h2, at::mm_out(d_h2, d_ha, wa1), at::mm_out(d_h2_v, d_hv, wv1));
    // Trunk.
    at::tanh_backward_out(d_z2, d_h2, h2_s);
    at::mm_out(gw2, d_z2_t, h1_s);
    at::sum_out(gb2, d_z2, {0});
    at::tanh_backward_out(d_z1, at::mm_out(d_h1, d_z2, w2), h1_s);
    at::mm_out(gw1, d_z1_t, obs_s);
    at::sum_out(gb1, d_z1, {0});
    for (size_t i = 0; i < copies.size(); i += 2) copies[i].copy_(copies[i + 1]);
    const double loss_value = loss.item<double>();
    // Gradient-norm clip, the coefficient in double; then Adam's fused kernel.
    const double norm = at::linalg_vector_norm(grad).item<double>();
    if (norm > max_norm) grad.mul_(max_norm / (norm + 1e-6));
    step.add_(1);
    at::_fused_adam_({flat}, {grad}, {exp_avg}, {exp_avg_sq}, {}, {step}, lr, beta1, beta2,
                     0.0, eps, false, false);
    return loss_value;
  }
};

// Acting: network.DuelingForward.run, call for call, for any number of networks. It keeps the
// GIL: its 14 ops take a few microseconds each, and torch's Python bindings release and re-take
// the GIL around every one, which on a busy server means waiting for it 14 times a step.
struct Forward {
  std::vector<Tensor> fwd;  // per layer in run order, per network: bias, W^T, input, output rows
  std::vector<Tensor> b;  // h1, h2, ha, hv, adv, val, q, mean, n_actions
  Forward(std::vector<Tensor> layers, std::vector<Tensor> buffers)
      : fwd(std::move(layers)), b(std::move(buffers)) {
    TORCH_CHECK(!fwd.empty() && fwd.size() % 24 == 0 && b.size() == 9, "wrong tensor count");
  }

  Tensor run() {
    const size_t nets = fwd.size() / 24;
    for (size_t layer = 0; layer < 6; ++layer) {
      for (size_t net = 0; net < nets; ++net) {
        Tensor* p = &fwd[(layer * nets + net) * 4];
        at::addmm_out(p[3], p[0], p[2], p[1]);
      }
      if (layer == 0) at::tanh_out(b[0], b[0]);
      if (layer == 1) at::tanh_out(b[1], b[1]);
      if (layer == 3) {
        at::relu_(b[2]);
        at::relu_(b[3]);
      }
    }
    at::sum_out(b[7], b[4], {-1}, true);
    at::div_out(b[7], b[7], b[8]);
    at::add_out(b[6], b[5], b[4]);
    at::sub_out(b[6], b[6], b[7]);
    return b[6];
  }
};
}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  pybind11::class_<Update>(m, "Update")
      .def(pybind11::init<std::vector<at::Tensor>, std::vector<at::Tensor>,
                          std::vector<at::Tensor>>())
      .def("run", &Update::run);
  pybind11::class_<Forward>(m, "Forward")
      .def(pybind11::init<std::vector<at::Tensor>, std::vector<at::Tensor>>())
      .def("run", &Forward::run);
}
"""


def source() -> str:
    """The C++ source, with one named reference per entry of ``TENSORS``."""
    unpack = " ".join(f"Tensor& {name} = t[{i}];" for i, name in enumerate(TENSORS))
    return _SOURCE.replace("N_TENSORS", str(len(TENSORS))).replace("UNPACK", unpack)


_loaded: object | None | bool = False  # False: not tried yet in this process
_lock = threading.Lock()  # the server's warm-up thread and a session may ask at once


def load():
    """The compiled module (``Update``, ``Forward``), or ``None`` if it cannot be had here (one
    warning)."""
    global _loaded
    with _lock:
        if _loaded is False:
            _loaded = _build()
        return _loaded


NAME = "study_server_dqn_update"
CFLAGS = ["-O2"]


def build_key() -> str:
    """What decides the build, hashed: the environment (``sys.prefix``: each virtual environment
    has its own), torch's version and where it is installed (the headers and libraries the build
    names), the source and the compiler flags. Keyed by the module name alone, two environments
    on one machine shared one folder, and each load from the other rewrote its build file and
    rebuilt (10+ rebuilds of 28-110 s in 20 minutes with two checkouts)."""
    import torch

    parts = (sys.prefix, torch.__version__, os.path.dirname(torch.__file__), source(), *CFLAGS)
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]


def build_directory() -> str:
    """Where the module is built and cached: torch's default extension folder for this Python
    (``TORCH_EXTENSIONS_DIR`` overrides its root), one folder per ``build_key``."""
    from torch.utils.cpp_extension import get_default_build_root

    tag = f"py{sys.version_info.major}{sys.version_info.minor}_cpu"
    return os.path.join(get_default_build_root(), tag, f"{NAME}_{build_key()}")


def _build():
    if os.environ.get("STUDY_SERVER_NATIVE", "1") == "0":
        return None
    try:
        from torch.utils.cpp_extension import load_inline

        folder = build_directory()
        os.makedirs(folder, exist_ok=True)
        # torch's own build lock is a file that only its owner deletes: a process killed while
        # holding it (it does at every load, for the ~1 s ninja takes to check the build, and
        # for a whole build) leaves it behind, and every later load_inline waits for it for ever
        # (seen: a SIGKILLed server's left every new session stuck loading its copilot). Every
        # load here first takes this fcntl lock, which the OS drops with its process; holding
        # it, a torch lock file can only be stale, and is removed.
        with open(folder + ".flock", "w") as held:
            if fcntl is not None:
                fcntl.flock(held, fcntl.LOCK_EX)
                with contextlib.suppress(FileNotFoundError):
                    os.remove(os.path.join(folder, "lock"))
            module = load_inline(
                name=NAME,
                cpp_sources=[source()],
                extra_cflags=CFLAGS,
                build_directory=folder,
                verbose=False,
            )
        return module
    except Exception as e:  # no compiler, no ninja, a failed build: the Python pass instead
        first = (str(e).strip().splitlines() or [type(e).__name__])[-1]
        warnings.warn(
            f"DQN update: the C++ pass could not be built ({type(e).__name__}: {first[:200]}); "
            "using the Python pass (the same results, slower)",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
