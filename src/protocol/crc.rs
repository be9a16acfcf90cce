//! CRC-16/IBM-3740 (also known as CRC-16/CCITT-FALSE): width 16,
//! polynomial 0x1021, initial value 0xFFFF, no reflection, no final XOR;
//! check value (CRC of ASCII "123456789") 0x29B1.

/// The CRC-16/IBM-3740 of `data`, bit by bit (no table: a few bytes of
/// code for small controllers, and fast enough for 250-byte packets).
pub fn crc16_ibm3740(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in data {
        crc ^= (b as u16) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catalogue_check_value() {
        assert_eq!(crc16_ibm3740(b"123456789"), 0x29B1);
        assert_eq!(crc16_ibm3740(b""), 0xFFFF);
    }
}
