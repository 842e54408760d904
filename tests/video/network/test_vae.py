"""KL-f8 VAE parity (encode posterior, scaled sample, decode) and the per-frame video layout."""


import pytest
import torch

from anymole_core.video.network.vae import AutoencoderKL, VAEConfig

PREFIX = "first_stage_model."


@pytest.fixture(scope="module")
def vae(fx, tiny_config):
    cfg = tiny_config
    v = AutoencoderKL(VAEConfig.from_official(cfg["model"]["params"]["first_stage_config"]["params"])).eval()
    v.load_state_dict({k[len(PREFIX):]: fx.get_tensor(k) for k in fx.keys() if k.startswith(PREFIX)}, strict=True)
    return v


def close(a, ref, rel=1e-5):
    assert a.shape == ref.shape
    err = (a - ref).abs().max().item()
    assert err <= 1e-5 + rel * ref.abs().max().item(), err


def test_encode_posterior(fx, vae):
    with torch.no_grad():
        post = vae.encode(fx.get_tensor("vae.x"))
    close(post.mean, fx.get_tensor("vae.mean"))
    close(post.logvar, fx.get_tensor("vae.logvar"))


def test_scaled_sample_and_decode(fx, vae):
    with torch.no_grad():
        z = vae.encode_latents(fx.get_tensor("vae.x"), noise=fx.get_tensor("vae.noise"))
        close(z, fx.get_tensor("vae.z"))
        close(vae.decode(fx.get_tensor("vae.mean")), fx.get_tensor("vae.dec_mean"))
        close(vae.decode_latents(fx.get_tensor("vae.z")), fx.get_tensor("vae.dec_z"))
        # the mode is 0.18215 * mean, not the sample
        mode = vae.encode_latents(fx.get_tensor("vae.x"), sample=False)
        close(mode, 0.18215 * fx.get_tensor("vae.mean"))
        assert (mode - z).abs().max() > 1e-3


def test_video_layout_per_frame(fx, vae):
    first, last = fx.get_tensor("ddim.frame_first"), fx.get_tensor("ddim.frame_last")
    video = torch.stack([first, last], dim=2)  # [B, 3, T=2, H, W]
    noise = torch.stack([fx.get_tensor("ddim.vae_noise_first"), fx.get_tensor("ddim.vae_noise_last")], dim=2)
    with torch.no_grad():
        z = vae.encode_latents(video, noise=noise)
        assert z.shape == (2, 4, 2, 8, 16)
        close(z[:, :, 0], fx.get_tensor("ddim.z_first"))
        close(z[:, :, 1], fx.get_tensor("ddim.z_last"))
        x = fx.get_tensor("ddim.x_final")[:, :, [0, 5, 10, 15]]
        dec1 = vae.decode_latents(x, chunk=1)
        dec3 = vae.decode_latents(x, chunk=3)
    close(dec1, fx.get_tensor("ddim.decoded_frames"))
    assert dec1.shape == (2, 3, 4, 64, 128)
    assert (dec1 - dec3).abs().max() < 1e-4


def test_generator_sampling_is_deterministic(vae):
    x = torch.rand(2, 3, 16, 16) * 2 - 1
    with torch.no_grad():
        a = vae.encode_latents(x, generator=torch.Generator().manual_seed(3))
        b = vae.encode_latents(x, generator=torch.Generator().manual_seed(3))
        c = vae.encode_latents(x, generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_full_config_keys():
    with torch.device("meta"):
        v = AutoencoderKL(VAEConfig.full())
    sd = v.state_dict()
    assert len(sd) == 248
    assert sd["encoder.conv_out.weight"].shape == (8, 512, 3, 3)
    assert sd["decoder.up.0.block.0.nin_shortcut.weight"].shape == (128, 256, 1, 1)
    assert sd["quant_conv.weight"].shape == (8, 8, 1, 1)
