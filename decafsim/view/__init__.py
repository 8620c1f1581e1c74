"""``decafsim view``: any result in the browser, and live pressing of the head (viser, docs/view.md).

- :func:`~decafsim.view.loaders.load_view` reads a run folder, dataset, episode or (through a function
  the command passes in) a USD stage into one :class:`~decafsim.view.loaders.ViewData`;
- :class:`~decafsim.view.server.RecordingViewer` shows it: head coloured by |displacement|, stiffness or
  contact, hand, skull, episode camera and images, a timeline at the recording's frame rate;
- :class:`~decafsim.view.live.LiveViewer` runs the solver in a background thread while the user drags
  the fingertip or the hand and sets the stiffness and solver parameters;
- :class:`~decafsim.view.browser.HeadlessPage` opens a page in headless Chromium (``--screenshot``, tests).

Needs numpy, viser and matplotlib (the ``view`` extra); no pxr, no torch.
"""

from .loaders import COLOR_FIELDS, ViewData, load_view
from .server import HeadScene, RecordingViewer, ViewerError, start_server

__all__ = ["COLOR_FIELDS", "ViewData", "load_view", "HeadScene", "RecordingViewer", "ViewerError", "start_server"]
