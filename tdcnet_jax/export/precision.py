"""Which precision an exported model runs at: the one rule both runtimes apply."""

from __future__ import annotations

from tdcnet_jax.errors import UserError


def check_precision(path: str, precision: str | None, quantized: bool) -> str:
    """The precision to run ``path`` at (None: the file's own); UserError for a quantized file
    asked to run as float or a float file asked to run as int8."""
    if precision is None:
        return "int8" if quantized else "f32"
    if quantized and precision not in ("int8", "auto"):
        raise UserError(f"{path}: an INT8 model (python -m tdcnet_jax.export --int8); run it "
                        f"with precision int8, not {precision}")
    if precision == "int8" and not quantized:
        raise UserError(f"{path}: a float32 model; precision int8 runs the file python -m "
                        f"tdcnet_jax.export --int8 writes (model_int8.xml)")
    return precision
