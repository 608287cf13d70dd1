# Age layer. known_control: the estimator also sees the current control, age 0.
known_control: false
