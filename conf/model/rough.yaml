# PLACEHOLDER owned by the rough-stage helper.
_target_: kspecpose.lit.RoughPoseModule
