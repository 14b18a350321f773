"""Notebook widgets: the MPR target picker (thesis II-D.1).

``TargetPicker`` holds the state and callbacks (plain Python, tested without a browser);
``PickerWidget`` is its ipywidgets + matplotlib shell for JupyterLab.
"""

from .picker import PickerWidget, TargetPicker, interactive_backend

__all__ = ["TargetPicker", "PickerWidget", "interactive_backend"]
