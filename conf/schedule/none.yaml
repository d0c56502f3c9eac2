# @package model
# A constant learning rate; also the blank that a schedule of another kind starts from, since merging a
# config over the model's ExponentialLR would keep its `gamma` (which another scheduler does not take).
scheduler: null
