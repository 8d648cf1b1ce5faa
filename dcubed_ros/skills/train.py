"""Training of the skill VAE and the diffusion models: `dcubed train vae|ldm|raw-ldm --profile quick|paper`.

    python -m dcubed_ros.skills.train vae --profile quick --out runs/skills/quick
    python -m dcubed_ros.skills.train ldm --profile quick --out runs/skills/quick    # uses <out>/vae.pt
    python -m dcubed_ros.skills.train raw-ldm --profile quick --out runs/skills/quick  # no VAE: raw actions

`raw-ldm` is the "without skills" ablation (raw_diffusion.py): the LDM's network and schedule over 15
tokens of 10 raw actions each, written to <out>/raw_ldm.pt.

Data: the synthetic play dataset of the profile (config/skills.yaml, `data`) unless `--data` names play
datasets (.npz written by PlayData.save, or MCAP logs with /leap_hand/joint_states). The last episodes
are held out (`holdout_fraction`) and give the validation curves.

Each run writes <out>/<kind>.pt (kind vae, ldm or raw_ldm: model, config, profile, dataset hash, optimiser
and RNG state, loss history; rewritten every `save_every` steps and at the end, atomically) and
<out>/<kind>_loss.png.
`--resume` continues a run from <out>/<kind>.pt up to the step count (the same profile, model settings and
data are required). Works on CPU or CUDA (`--device`).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from . import checkpoint as ckpt
from .ldm import LatentDiffusion, LDMConfig
from .play_data import PlayData
from .pretrained import vae_from_checkpoint
from .raw_diffusion import action_stats, build_raw_ldm, set_action_stats, to_tokens
from .settings import shipped_play_path, skills_profile
from .vae import SkillVAE, VAEConfig


# ---------------------------------------------------------------------------------------------- data
def load_play_data(cfg: dict, paths: list[str] | None = None) -> PlayData:
    """The play dataset for training: `paths` (.npz / .mcap) if given, else the shipped play data file
    (config/skills.yaml `data.file`; `dcubed play generate` makes it)."""
    if not paths:
        return PlayData.load(shipped_play_path(cfg))
    parts = []
    for p in paths:
        if str(p).endswith(".mcap"):
            from .mcap_import import import_mcap

            parts.append(import_mcap(p, profile=cfg["profile"]))
        else:
            parts.append(PlayData.load(p))
    return parts[0] if len(parts) == 1 else PlayData.concatenate(parts)


def split_data(cfg: dict, data: PlayData):
    return data.split(cfg["data"]["holdout_fraction"])


def build_vae(cfg: dict) -> SkillVAE:
    v = cfg["vae"]
    return SkillVAE(VAEConfig(action_dim=cfg["action_dim"], horizon=cfg["skill_horizon"], latent_dim=v["latent_dim"],
                              hidden=v["hidden"], layers=v["layers"], kl_weight=v["kl_weight"],
                              displacement_weight=v.get("displacement_weight", 0.0),
                              output_scale=v.get("output_scale", 1.0)))


def build_ldm(cfg: dict, latent_dim: int) -> LatentDiffusion:
    m = cfg["ldm"]
    return LatentDiffusion(LDMConfig(latent_dim=latent_dim, n_tokens=cfg["trajectory_steps"] // cfg["skill_horizon"],
                                     n_layer=m["n_layer"], n_head=m["n_head"], n_embd=m["n_embd"],
                                     dropout=m["dropout"], diffusion_steps=m["diffusion_steps"],
                                     cosine_s=m["cosine_s"], max_beta=m["max_beta"], skip=m.get("skip", True),
                                     loss_weight=m.get("loss_weight", "snr+1")))


@torch.no_grad()
def chunk_latents(vae: SkillVAE, data: PlayData, device="cpu", batch: int = 4096):
    """Latent means of every H-chunk (stride 1) of `data`: (starts (M,), mu (M, Z))."""
    H = vae.cfg.horizon
    starts = data.window_starts(H)
    acts = torch.from_numpy(data.actions)
    mus = []
    for k in range(0, len(starts), batch):
        idx = torch.from_numpy(starts[k:k + batch])
        x = acts[idx[:, None] + torch.arange(H)].to(device)
        mus.append(vae.encode(x)[0].cpu())
    return starts, torch.cat(mus)


def trajectory_latents(vae: SkillVAE, data: PlayData, n_tokens: int, stride: int = 1, device="cpu"):
    """Skill trajectories of the play data: every window of n_tokens * H steps (start stride `stride`) as
    its n_tokens consecutive chunk latents (W, n_tokens, Z), plus the chunk latents themselves (M, Z)."""
    H = vae.cfg.horizon
    starts, mu = chunk_latents(vae, data, device)
    row = np.full(data.n_steps, -1, np.int64)
    row[starts] = np.arange(len(starts))
    w = data.window_starts(n_tokens * H, stride)
    rows = row[w[:, None] + H * np.arange(n_tokens)]
    assert (rows >= 0).all()
    return mu[torch.from_numpy(rows)], mu


# ---------------------------------------------------------------------------------------------- helpers
def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("dcubed train: --device cuda asked for, but torch sees no CUDA device")
    return torch.device(name)


def save_loss_plot(history: dict, path: Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in history if k != "step" and k != "val_step" and history[k]]
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for k in keys:
        x = history["val_step"] if k.startswith("val") else history["step"]
        ax.plot(x, history[k], label=k, lw=1.2)
    ax.set_yscale("log")
    ax.set_xlabel("training step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


class Run:
    """The bookkeeping shared by both trainings: resume, step loop with a progress bar, saving."""

    def __init__(self, kind: str, args, cfg: dict, model: torch.nn.Module, tcfg: dict, dataset: dict, extra: dict):
        self.kind, self.args, self.cfg, self.model, self.tcfg = kind, args, cfg, model, tcfg
        self.dataset, self.extra = dataset, extra
        self.path = Path(args.out) / f"{kind}.pt"
        self.device = pick_device(args.device)
        self.model.to(self.device)
        self.opt = torch.optim.Adam(model.parameters(), lr=tcfg["lr"], weight_decay=tcfg.get("weight_decay", 0.0))
        self.gen = torch.Generator(device=self.device).manual_seed(tcfg["seed"] + 1)
        self.step, self.elapsed = 0, 0.0
        self.history = {"step": [], "loss": [], "val_step": []}
        if args.resume:
            self._resume()

    def _resume(self):
        data = ckpt.load(self.path, self.kind, profile=self.cfg["profile"], map_location=self.device)
        if data["model_config"] != self.model.cfg.to_dict():
            raise ckpt.CheckpointError(f"{self.path}: model settings differ from profile {self.cfg['profile']!r}'s; "
                                       "cannot resume")
        if data["dataset"]["hash"] != self.dataset["hash"]:
            raise ckpt.CheckpointError(f"{self.path} was trained on other play data (hash "
                                       f"{data['dataset']['hash'][:12]} vs {self.dataset['hash'][:12]}); cannot resume")
        for k, v in self.extra.items():
            if k.endswith("_hash") and data.get(k) != v:
                raise ckpt.CheckpointError(f"{self.path}: {k} differs from the current one; cannot resume")
        self.model.load_state_dict(data["model"])
        if data.get("optimizer"):
            self.opt.load_state_dict(data["optimizer"])
        for g in self.opt.param_groups:
            g["lr"] = self.tcfg["lr"]
        self.step, self.elapsed = int(data["step"]), float(data.get("elapsed_s", 0.0))
        self.history = {k: list(v) for k, v in data["history"].items()}
        if data.get("rng") is not None and self.device.type == "cpu":
            self.gen.set_state(data["rng"])
        print(f"resuming {self.path} at step {self.step}")

    def save(self):
        ckpt.save(self.path, {
            "kind": self.kind, "profile": self.cfg["profile"], "model_config": self.model.cfg.to_dict(),
            "train_config": dict(self.tcfg), "dataset": self.dataset, "model": {k: v.detach().cpu() for k, v in
                                                                                 self.model.state_dict().items()},
            "optimizer": self.opt.state_dict(), "step": self.step, "elapsed_s": self.elapsed,
            "rng": self.gen.get_state() if self.device.type == "cpu" else None,
            "history": self.history, "command": " ".join(sys.argv), **self.extra})
        save_loss_plot(self.history, self.path.with_name(f"{self.kind}_loss.png"),
                       f"{self.kind} ({self.cfg['profile']} profile)")

    def loop(self, train_step, validate):
        from tqdm import tqdm

        total = self.tcfg["steps"]
        if self.step >= total:
            print(f"{self.path} is already trained to step {self.step} (of {total})")
            return
        bar = tqdm(total=total, initial=self.step, desc=f"train {self.kind} ({self.device.type})", unit="step",
                   dynamic_ncols=True, mininterval=1.0)
        run_loss, n = 0.0, 0
        t0 = time.time()
        while self.step < total:
            self.model.train()
            loss = train_step()
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
            self.opt.step()
            self.step += 1
            run_loss += loss.item()
            n += 1
            bar.update(1)
            if self.step % self.tcfg["log_every"] == 0 or self.step == total:
                self.model.eval()
                with torch.no_grad():
                    vals = validate()
                self.history["step"].append(self.step)
                self.history["loss"].append(run_loss / n)
                self.history["val_step"].append(self.step)
                for k, v in vals.items():
                    self.history.setdefault(k, []).append(float(v))
                bar.set_postfix(loss=f"{run_loss / n:.4g}", **{k: f"{v:.4g}" for k, v in vals.items()})
                run_loss, n = 0.0, 0
            if self.step % self.tcfg["save_every"] == 0 or self.step == total:
                self.elapsed += time.time() - t0
                t0 = time.time()
                self.save()
        bar.close()
        last = {k: v[-1] for k, v in self.history.items() if k not in ("step", "val_step") and v}
        print(f"wrote {self.path} (step {self.step}, {self.elapsed:.0f} s of training; "
              + ", ".join(f"{k} {v:.4g}" for k, v in last.items()) + ")")


def _train_config(cfg: dict, kind: str, args) -> dict:
    t = dict(cfg[f"{kind}_train"])
    for k in ("steps", "batch_size", "lr"):
        if getattr(args, k, None) is not None:
            t[k] = getattr(args, k)
    t["seed"] = args.seed
    return t


def _dataset_info(data: PlayData) -> dict:
    return {"hash": data.hash(), "steps": data.n_steps, "episodes": data.n_episodes,
            "source": data.info.get("source", "?")}


# ---------------------------------------------------------------------------------------------- trainings
def train_vae(args) -> Path:
    cfg = skills_profile(args.profile)
    torch.manual_seed(args.seed)
    data = load_play_data(cfg, args.data)
    train, held = split_data(cfg, data)
    model = build_vae(cfg)
    H = model.cfg.horizon
    tcfg = _train_config(cfg, "vae", args)
    run = Run("vae", args, cfg, model, tcfg, _dataset_info(data), {})
    dev = run.device
    acts = torch.from_numpy(train.actions).to(dev)
    starts = torch.from_numpy(train.window_starts(H)).to(dev)
    val = torch.from_numpy(held.windows(H, stride=H)).to(dev)
    val_mean_err = ((val - val.mean(0, keepdim=True)) ** 2).mean().item()
    print(f"play data: {data.n_steps} steps in {data.n_episodes} episodes ({data.info.get('source')}); "
          f"training on {len(starts)} chunks, {len(val)} held-out chunks; VAE {model.n_params():,} parameters")
    offs = torch.arange(H, device=dev)

    def step():
        idx = starts[torch.randint(0, len(starts), (tcfg["batch_size"],), device=dev, generator=run.gen)]
        return model.loss(acts[idx[:, None] + offs])["loss"]

    def validate():
        recon, mu, logvar = model(val, sample=False)
        kl = 0.5 * (mu ** 2 + logvar.exp() - 1.0 - logvar).sum(1).mean()
        mse = ((recon - val) ** 2).mean().item()
        drift = ((recon - val).sum(1) ** 2).mean().sqrt().item()  # RMS of each number's error summed over the chunk
        return {"val_mse": mse, "val_mse_over_mean_chunk": mse / val_mean_err, "val_kl": kl.item(),
                "val_chunk_drift": drift}

    run.loop(step, validate)
    return run.path


def train_ldm(args) -> Path:
    cfg = skills_profile(args.profile)
    torch.manual_seed(args.seed)
    vae_path = Path(args.vae) if args.vae else Path(args.out) / "vae.pt"
    vdata = ckpt.load(vae_path, "vae", profile=args.profile)
    vae = vae_from_checkpoint(vdata)
    data = load_play_data(cfg, args.data)
    if vdata["dataset"]["hash"] != data.hash():
        print(f"note: {vae_path} was trained on other play data than this LDM run uses", file=sys.stderr)
    train, held = split_data(cfg, data)
    n_tok = cfg["trajectory_steps"] // cfg["skill_horizon"]
    z_train, mu_train = trajectory_latents(vae, train, n_tok)
    z_val, _ = trajectory_latents(vae, held, n_tok, stride=cfg["skill_horizon"])
    model = build_ldm(cfg, vae.cfg.latent_dim)
    model.set_latent_stats(mu_train.mean(0), mu_train.std(0))
    tcfg = _train_config(cfg, "ldm", args)
    extra = {"vae_hash": ckpt.state_hash(vdata["model"]), "vae_file": str(vae_path)}
    run = Run("ldm", args, cfg, model, tcfg, _dataset_info(data), extra)
    dev = run.device
    zt = model.normalise(z_train.to(dev))
    zv = model.normalise(z_val.to(dev))
    print(f"play data: {data.n_steps} steps; {len(zt)} training and {len(zv)} held-out skill trajectories of "
          f"{n_tok} latents; LDM {model.n_params():,} parameters")
    def step():
        idx = torch.randint(0, len(zt), (tcfg["batch_size"],), device=dev, generator=run.gen)
        return model.loss(zt[idx], generator=run.gen)

    run.loop(step, denoising_validation(model, zv))
    return run.path


def denoising_validation(model, zv):
    """The held-out denoising error of a diffusion model on clean samples zv: x0 predicted from zv noised to
    a random step (drawn once, so the curve is smooth) and to step 10. Returns the `validate` of Run.loop."""
    gen = torch.Generator(device=zv.device).manual_seed(1234)
    steps = torch.randint(0, model.n_steps, (len(zv),), device=zv.device, generator=gen)
    noise = torch.randn(zv.shape, device=zv.device, generator=gen)
    small = torch.full((len(zv),), 10, device=zv.device, dtype=torch.long)

    def validate():
        x0 = model.predict_x0(model.q_sample(zv, steps, noise), steps)
        x0s = model.predict_x0(model.q_sample(zv, small, noise), small)
        return {"val_mse": ((x0 - zv) ** 2).mean().item(), "val_mse_i10": ((x0s - zv) ** 2).mean().item()}

    return validate


def train_raw_ldm(args) -> Path:
    """The diffusion model over raw action trajectories (the "without skills" ablation; raw_diffusion.py)."""
    cfg = skills_profile(args.profile)
    torch.manual_seed(args.seed)
    data = load_play_data(cfg, args.data)
    train, held = split_data(cfg, data)
    model = build_raw_ldm(cfg)
    T, A = cfg["trajectory_steps"], cfg["action_dim"]
    chunk = model.cfg.latent_dim // A
    mean, std = action_stats(train)
    set_action_stats(model, mean, std)
    tcfg = _train_config(cfg, "raw_ldm", args)
    run = Run("raw_ldm", args, cfg, model, tcfg, _dataset_info(data), {"chunk": chunk, "action_dim": A})
    dev = run.device
    acts = (torch.from_numpy(train.actions).to(dev) - model.latent_mean[:A]) / model.latent_std[:A]  # normalised
    starts = torch.from_numpy(train.window_starts(T)).to(dev)
    zv = model.normalise(to_tokens(torch.from_numpy(held.windows(T, stride=cfg["skill_horizon"])).to(dev), chunk))
    if len(starts) == 0 or len(zv) == 0:
        raise ValueError(f"play data has no {T}-step window inside one episode (training or held out)")
    print(f"play data: {data.n_steps} steps; {len(starts)} training and {len(zv)} held-out action trajectories of "
          f"{model.cfg.n_tokens} tokens of {chunk} x {A}; raw-action LDM {model.n_params():,} parameters")
    offs = torch.arange(T, device=dev)

    def step():
        idx = starts[torch.randint(0, len(starts), (tcfg["batch_size"],), device=dev, generator=run.gen)]
        return model.loss(to_tokens(acts[idx[:, None] + offs], chunk), generator=run.gen)

    run.loop(step, denoising_validation(model, zv))
    return run.path


TRAININGS = {"vae": train_vae, "ldm": train_ldm, "raw-ldm": train_raw_ldm}


# ---------------------------------------------------------------------------------------------- command
def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("model", choices=list(TRAININGS), help=(
        "which model: vae (the skill VAE), ldm (the latent diffusion model over its skill latents; needs a "
        "VAE), or raw-ldm (the same diffusion model over raw action trajectories, 15 tokens of 10 actions, "
        "for the 'without skills' ablation; no VAE; writes raw_ldm.pt)"))
    p.add_argument("--profile", default="quick", choices=["quick", "paper"],
                   help="model and training sizes from config/skills.yaml (default: quick)")
    p.add_argument("--out", help="output folder for <model>.pt and <model>_loss.png (raw-ldm: raw_ldm.pt, "
                                 "raw_ldm_loss.png; default: runs/skills/<profile>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out up to the step count")
    p.add_argument("--data", action="append", metavar="FILE",
                   help="play data: a .npz dataset or an MCAP log (repeatable); default: the synthetic generator")
    p.add_argument("--vae", help="(ldm) the VAE checkpoint whose latents to model (default: <out>/vae.pt)")
    p.add_argument("--steps", type=int, help="training steps (default: the profile's)")
    p.add_argument("--batch-size", type=int, dest="batch_size", help="minibatch size (default: the profile's)")
    p.add_argument("--lr", type=float, help="Adam learning rate (default: the profile's)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation, batches and noise (default: 0)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="default: auto (cuda if usable)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's choice)")
    return p


def build_parser(prog: str = "dcubed train") -> argparse.ArgumentParser:
    return add_arguments(argparse.ArgumentParser(prog=prog, description=(
        "Train the skill VAE, the latent diffusion model over its skills, or the diffusion model over raw "
        "actions (raw-ldm, the 'without skills' ablation) on the play dataset; writes <model>.pt and "
        "<model>_loss.png to --out, resumable with --resume.")))


def run_args(args) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.out is None:
        args.out = str(Path("runs") / "skills" / args.profile)
    try:
        TRAININGS[args.model](args)
    except (ckpt.CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"dcubed train {args.model}: {e}", file=sys.stderr)
        return 2
    return 0


def main(argv=None) -> int:
    return run_args(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
