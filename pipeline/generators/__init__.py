"""Object generators (paper section 3.2.1) behind one interface (`base.Generator`):
library retrieval by label and appearance, depth-lift, user uploads. See docs/backends.md."""

from pipeline.generators.base import Generator, object_yaw
from pipeline.generators.depth_lift import DepthLiftGenerator
from pipeline.generators.library import LibraryGenerator
from pipeline.generators.upload import UploadGenerator

__all__ = ["DepthLiftGenerator", "Generator", "LibraryGenerator", "UploadGenerator", "object_yaw"]
