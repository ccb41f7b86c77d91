//! Value parsers for the command line's numbers, so that a count of 0 or a size that is not a
//! finite positive number is refused with the flag's name before any work starts.

/// A count of one or more.
pub fn count<T>(text: &str) -> Result<T, String>
where
    T: std::str::FromStr + PartialEq + From<u8>,
    T::Err: std::fmt::Display,
{
    match text.parse::<T>() {
        Ok(n) if n == T::from(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// A finite number above 0.
pub fn positive(text: &str) -> Result<f64, String> {
    let x = finite(text)?;
    if x > 0.0 { Ok(x) } else { Err("must be above 0".into()) }
}

/// A finite number of 0 or more.
pub fn non_negative(text: &str) -> Result<f64, String> {
    let x = finite(text)?;
    if x >= 0.0 { Ok(x) } else { Err("must be 0 or more".into()) }
}

fn finite(text: &str) -> Result<f64, String> {
    let x = text.parse::<f64>().map_err(|e| e.to_string())?;
    if x.is_finite() { Ok(x) } else { Err("must be a finite number".into()) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_start_at_one_and_sizes_are_finite() {
        assert_eq!(count::<usize>("3"), Ok(3));
        assert!(count::<usize>("0").is_err() && count::<u64>("-1").is_err() && count::<usize>("x").is_err());
        assert_eq!(positive("0.5"), Ok(0.5));
        assert!(positive("0").is_err() && positive("NaN").is_err() && positive("inf").is_err());
        assert_eq!(non_negative("0"), Ok(0.0));
        assert!(non_negative("-0.1").is_err() && non_negative("NaN").is_err());
    }
}
