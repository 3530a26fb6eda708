"""Pictures: training curves and grids (`plots`, matplotlib imported lazily), pose overlays on
crops and images (`overlays`), a dataset's preview sheet (`dataset_preview`)."""
