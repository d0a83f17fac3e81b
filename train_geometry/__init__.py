"""The image2mass geometry module: a timm backbone that predicts a thickness grid from RGB."""
