"""Diffusion maths: EDM preconditioning, sigma densities, schedules and samplers (karras), and DDPM (ddpm)."""
