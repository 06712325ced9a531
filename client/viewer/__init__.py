"""recede's browser viewer (``recede view``): any agent on a server, in a web page.

It needs the ``view`` extra (``pip install "recede[view]"``, which pins viser). Only
:mod:`recede.client.viewer.page` imports viser; :mod:`recede.client.viewer.scene` turns a MuJoCo
model into meshes and poses, :mod:`recede.client.viewer.app` is the viewer itself. Importing
``recede.client`` does not import this package.
"""

from recede.client.viewer.app import Viewer, ViewerError

__all__ = ["Viewer", "ViewerError"]
