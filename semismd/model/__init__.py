"""The Semi-SMD network (paper §III): ResNet-34, MobileSAM TinyViT, semantic adapter,
STST, depth decoder, depth-enhanced joint pose, and the assembled :class:`SemiSMD`."""
from .resnet import ResNet34, load_torchvision_resnet34, torchvision_resnet34_shapes
from .sam import MobileSAMEncoder, SemanticEncoder, TinySemanticEncoder, sam_content_grid
from .semismd import MIN_SIZE, SIZE_MULTIPLE, ModelConfig, SemiSMD, image_size_problem
from .tiny_vit import TinyViT, mobilesam_tiny_vit

__all__ = ["ModelConfig", "SemiSMD", "image_size_problem", "SIZE_MULTIPLE", "MIN_SIZE", "ResNet34", "load_torchvision_resnet34", "torchvision_resnet34_shapes",
           "SemanticEncoder", "MobileSAMEncoder", "TinySemanticEncoder", "sam_content_grid", "TinyViT",
           "mobilesam_tiny_vit"]
