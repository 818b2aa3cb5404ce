"""Pictures of the study: matplotlib rendering and the notebooks' ipywidgets explorers."""
