# @package methods.coffee
# COFFEE as it ships: Coffee.extract / Coffee.match, i.e. the model's working scale and match rule.
_target_: coffee.eval.coffee_method.CoffeeMethod
checkpoint: ${checkpoint}   # null: the shipped reference model
device: ${device}
max_keypoints: null         # override the model's keypoint budget (null: its own, as the pipeline runs it)
match_rule: null            # another MatchRule (e.g. {min_score: 0.0, max_matches: 100000}); with `name`, a labelled row
name: COFFEE
runtime: auto               # Coffee.from_pretrained's: auto (ONNX Runtime for the shipped weights on a CPU), torch, onnx, bf16
allow_random: false         # with checkpoint null, random weights instead of the shipped model (smoke tests only)
model_config: {}            # CoffeeModel config of that random build (e.g. {matcher: {n_layers: 2}})
