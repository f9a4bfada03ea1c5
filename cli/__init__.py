"""The camplat-ident command-line interface (typer app only; the work is in camplat_ident)."""
